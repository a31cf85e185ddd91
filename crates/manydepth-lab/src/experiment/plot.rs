//! The learning curves as pictures: abs_rel against step, this implementation's scores beside
//! the published code's, each the mean over seeds with its range shaded; and the paired
//! differences of multi-frame and single-frame scores, with twice their standard error shaded.

use std::path::Path;

use anyhow::Result;
use manydepth::Mode;
use plotters::prelude::*;

use super::report::{multi_against, reports, scored_steps, Stat};
use super::{ExperimentResults, Scored, Variant};

/// Fonts tried for the labels (the picture is drawn without labels where none is found).
const FONTS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
];

/// One curve: its points (step, centre, low, high) and how it is drawn.
struct Curve {
    label: String,
    points: Vec<(f64, f64, f64, f64)>,
    colour: RGBColor,
}

fn ours(results: &ExperimentResults, scored: Scored, colour: RGBColor) -> Curve {
    of(
        results,
        Variant::Manydepth,
        scored,
        format!("ours, {}", scored.name()),
        colour,
    )
}

/// A variant's score against step.
fn of(
    results: &ExperimentResults,
    variant: Variant,
    scored: Scored,
    label: String,
    colour: RGBColor,
) -> Curve {
    let points = scored_steps(&results.runs, variant)
        .into_iter()
        .filter_map(|step| {
            let values: Vec<f64> = reports(&results.runs, variant, scored, step)
                .into_iter()
                .filter_map(|(_, r)| r.metrics.map(|m| m.abs_rel))
                .collect();
            band(step, &values)
        })
        .collect();
    Curve {
        label,
        points,
        colour,
    }
}

/// Multi-frame minus `other`, paired by seed: the mean and twice its standard error.
fn paired(results: &ExperimentResults, other: Scored, colour: RGBColor) -> Curve {
    let points = scored_steps(&results.runs, Variant::Manydepth)
        .into_iter()
        .filter_map(|step| {
            let f = multi_against(&results.runs, other, step)?;
            let twice_se = 2.0 * f.standard_error;
            Some((
                step as f64,
                f.difference,
                f.difference - twice_se,
                f.difference + twice_se,
            ))
        })
        .collect();
    Curve {
        label: format!("multi - {}", other.name()),
        points,
        colour,
    }
}

fn published(results: &ExperimentResults, name: &str, colour: RGBColor) -> Curve {
    let steps: std::collections::BTreeSet<usize> = results
        .published
        .iter()
        .flat_map(|r| r.curve.iter().map(|p| p.step))
        .collect();
    let points = steps
        .into_iter()
        .filter_map(|step| {
            let values: Vec<f64> = results
                .published
                .iter()
                .filter_map(|r| r.curve.iter().find(|p| p.step == step))
                .filter_map(|p| p.scores.get(name).map(|m| m[0]))
                .collect();
            band(step, &values)
        })
        .collect();
    Curve {
        label: format!("published, {name}"),
        points,
        colour,
    }
}

fn band(step: usize, values: &[f64]) -> Option<(f64, f64, f64, f64)> {
    let stat: Stat = Stat::of(values)?;
    let lo = values.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    Some((step as f64, stat.mean, lo, hi))
}

/// Draws `<stem>.png` (the curves) and `<stem>_paired.png` (the paired differences) and
/// returns each picture's description and file name; none when there is nothing to draw.
pub fn learning_curves(results: &ExperimentResults, stem: &Path) -> Result<Vec<(String, String)>> {
    let mut curves = vec![
        ours(
            results,
            Scored::Network(Mode::Multi),
            RGBColor(31, 119, 180),
        ),
        ours(results, Scored::Network(Mode::Mono), RGBColor(255, 127, 14)),
        ours(results, Scored::Teacher, RGBColor(44, 160, 44)),
        of(
            results,
            Variant::GtPose,
            Scored::Network(Mode::Multi),
            "gt-pose control, multi".into(),
            RGBColor(23, 190, 207),
        ),
        of(
            results,
            Variant::Supervised,
            Scored::Teacher,
            "supervised ceiling".into(),
            RGBColor(188, 189, 34),
        ),
    ];
    let last = Variant::ALL
        .iter()
        .filter_map(|&v| scored_steps(&results.runs, v).last().copied())
        .max()
        .unwrap_or(1) as f64;
    let level = |label: &str, value: f64, colour| Curve {
        label: format!("{label} {value:.3}"),
        points: vec![(0.0, value, value, value), (last, value, value, value)],
        colour,
    };
    curves.push(level(
        "no network: row medians",
        results.reference.row_median.abs_rel,
        RGBColor(80, 80, 80),
    ));
    if !results.published.is_empty() {
        curves.extend([
            published(results, "multi", RGBColor(148, 103, 189)),
            published(results, "zero_cv", RGBColor(214, 39, 40)),
            published(results, "teacher", RGBColor(140, 86, 75)),
        ]);
    }
    let pictures = [
        (
            "abs_rel against training step (mean, range over seeds)",
            "abs_rel",
            curves,
            stem.with_extension("png"),
        ),
        (
            "multi-frame minus single-frame abs_rel, paired by seed (mean, ±2 standard errors)",
            "abs_rel difference (below 0: multi-frame better)",
            vec![
                paired(results, Scored::Network(Mode::Mono), RGBColor(255, 127, 14)),
                paired(results, Scored::Teacher, RGBColor(44, 160, 44)),
            ],
            stem.with_file_name(format!(
                "{}_paired.png",
                stem.file_name().unwrap_or_default().to_string_lossy()
            )),
        ),
    ];
    let mut drawn = vec![];
    for (caption, y_desc, mut curves, path) in pictures {
        curves.retain(|c| !c.points.is_empty());
        if curves.is_empty() {
            continue;
        }
        draw(&curves, caption, y_desc, &path)?;
        if let Some(name) = path.file_name() {
            drawn.push((caption.to_string(), name.to_string_lossy().into_owned()));
        }
    }
    Ok(drawn)
}

/// Draws `curves` (each a line through its centres over a shaded band) into the PNG `path`.
fn draw(curves: &[Curve], caption: &str, y_desc: &str, path: &Path) -> Result<()> {
    let labels = font_registered();
    let (w, h) = (960u32, 600u32);
    let mut buffer = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let (x_max, (y_lo, y_hi)) = extent(curves);
        let pad = (y_hi - y_lo).max(0.01) * 0.08;
        let mut builder = ChartBuilder::on(&root);
        builder.margin(20);
        if labels {
            builder
                .caption(caption, ("sans-serif", 22))
                .x_label_area_size(40)
                .y_label_area_size(60);
        }
        let mut chart = builder.build_cartesian_2d(0.0..x_max, (y_lo - pad)..(y_hi + pad))?;
        if labels {
            chart
                .configure_mesh()
                .x_desc("training step")
                .x_label_formatter(&|step| format!("{step:.0}"))
                .y_desc(y_desc)
                .draw()?;
        }
        if y_lo < 0.0 && y_hi > 0.0 {
            chart.draw_series(LineSeries::new([(0.0, 0.0), (x_max, 0.0)], BLACK))?;
        }
        for c in curves {
            let band: Vec<(f64, f64)> = c
                .points
                .iter()
                .map(|p| (p.0, p.3))
                .chain(c.points.iter().rev().map(|p| (p.0, p.2)))
                .collect();
            chart.draw_series(std::iter::once(Polygon::new(band, c.colour.mix(0.15))))?;
            let line = chart.draw_series(LineSeries::new(
                c.points.iter().map(|p| (p.0, p.1)),
                c.colour.stroke_width(2),
            ))?;
            if labels {
                let colour = c.colour;
                line.label(c.label.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            }
            chart.draw_series(
                c.points
                    .iter()
                    .map(|p| Circle::new((p.0, p.1), 3, c.colour.filled())),
            )?;
        }
        if labels {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::UpperRight)
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .label_font(("sans-serif", 16))
                .draw()?;
        }
        root.present()?;
    }
    let image = image::RgbImage::from_raw(w, h, buffer).expect("one RGB pixel per buffer entry");
    manydepth_io::colour::save_image(&image, path)?;
    Ok(())
}

/// Whether a font for the labels is there (registered once: ab_glyph keeps it for the
/// process); without one the plot has no text.
fn font_registered() -> bool {
    static LABELS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *LABELS.get_or_init(|| {
        FONTS
            .iter()
            .find_map(|f| std::fs::read(f).ok())
            .is_some_and(|bytes| {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok()
            })
    })
}

/// The last step of `curves` (at least 1) and the range of their bands.
fn extent(curves: &[Curve]) -> (f64, (f64, f64)) {
    let x_max = curves
        .iter()
        .flat_map(|c| c.points.iter().map(|p| p.0))
        .fold(1.0, f64::max);
    let y = curves
        .iter()
        .flat_map(|c| c.points.iter().flat_map(|p| [p.2, p.3]))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    (x_max, y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bands_span_the_seeds() {
        assert_eq!(band(50, &[0.5, 0.7, 0.6]), Some((50.0, 0.6, 0.5, 0.7)));
        assert_eq!(band(0, &[]), None);
    }
}
