//! Training augmentations: colour jitter with one set of parameters per sample (torchvision's
//! ColorJitter with brightness, contrast, saturation 0.8-1.2 and hue +-0.1, in a random order),
//! and horizontal flips.

use image::RgbImage;
use rand::RngExt;

/// One sample's jitter: factors and the order they apply in.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorJitter {
    /// Brightness factor.
    pub brightness: f32,
    /// Contrast factor (blend with the mean grey level).
    pub contrast: f32,
    /// Saturation factor (blend with each pixel's grey level).
    pub saturation: f32,
    /// Hue rotation in turns.
    pub hue: f32,
    /// The order of the four adjustments (0 brightness, 1 contrast, 2 saturation, 3 hue).
    pub order: [u8; 4],
}

impl ColorJitter {
    /// Draws parameters as the published loaders do (ranges 0.2, 0.2, 0.2, 0.1).
    pub fn sample(rng: &mut impl RngExt) -> Self {
        let mut order = [0u8, 1, 2, 3];
        for i in (1..4).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        Self {
            brightness: rng.random_range(0.8..1.2),
            contrast: rng.random_range(0.8..1.2),
            saturation: rng.random_range(0.8..1.2),
            hue: rng.random_range(-0.1..0.1),
            order,
        }
    }

    /// The jittered image.
    pub fn apply(&self, img: &RgbImage) -> RgbImage {
        let mut px: Vec<[f32; 3]> = img
            .pixels()
            .map(|p| p.0.map(|v| v as f32 / 255.0))
            .collect();
        for &op in &self.order {
            match op {
                0 => px
                    .iter_mut()
                    .for_each(|p| *p = p.map(|v| (v * self.brightness).clamp(0.0, 1.0))),
                1 => {
                    // Blend with the mean grey level, as torchvision's adjust_contrast.
                    let mean = px.iter().map(gray).sum::<f32>() / px.len().max(1) as f32;
                    px.iter_mut().for_each(|p| {
                        *p = p.map(|v| {
                            (self.contrast * v + (1.0 - self.contrast) * mean).clamp(0.0, 1.0)
                        })
                    });
                }
                2 => px.iter_mut().for_each(|p| {
                    let g = gray(p);
                    *p = p.map(|v| {
                        (self.saturation * v + (1.0 - self.saturation) * g).clamp(0.0, 1.0)
                    });
                }),
                _ => px.iter_mut().for_each(|p| *p = shift_hue(*p, self.hue)),
            }
        }
        let raw = px
            .iter()
            .flat_map(|p| p.map(|v| (v * 255.0).round() as u8))
            .collect();
        RgbImage::from_raw(img.width(), img.height(), raw).expect("same size")
    }
}

fn gray(p: &[f32; 3]) -> f32 {
    0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
}

/// Rotates the hue by `shift` turns (HSV).
fn shift_hue([r, g, b]: [f32; 3], shift: f32) -> [f32; 3] {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    if d <= 0.0 {
        return [r, g, b];
    }
    let h = if max == r {
        ((g - b) / d).rem_euclid(6.0)
    } else if max == g {
        (b - r) / d + 2.0
    } else {
        (r - g) / d + 4.0
    } / 6.0;
    let h = (h + shift).rem_euclid(1.0) * 6.0;
    let (s, v) = (d / max, max);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r1, g1, b1) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r1 + m, g1 + m, b1 + m]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neutral_jitter_is_the_identity_and_hue_turns_around() {
        let img = RgbImage::from_fn(4, 3, |x, y| image::Rgb([x as u8 * 60, y as u8 * 80, 200]));
        let none = ColorJitter {
            brightness: 1.0,
            contrast: 1.0,
            saturation: 1.0,
            hue: 0.0,
            order: [0, 1, 2, 3],
        };
        assert_eq!(none.apply(&img), img);
        let p = shift_hue([1.0, 0.0, 0.0], 1.0 / 3.0);
        assert!(
            (p[0]).abs() < 1e-6 && (p[1] - 1.0).abs() < 1e-6,
            "red turns green: {p:?}"
        );
    }
}
