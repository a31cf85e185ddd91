//! The synthetic data: its depth agrees with the geometry it renders, its poses and depths agree
//! between frames, and a seed reproduces it.

use std::path::Path;

use manydepth_train::data::kitti::{read_depth_png, read_poses};
use manydepth_train::transform::{invert_rigid, mul};

use super::world::{World, WorldOptions, CAMERA_HEIGHT};
use super::{camera, drive_folder, run_synth, SynthOptions};

fn bare_road(frames: usize) -> World {
    World::generate(
        7,
        &WorldOptions {
            frames,
            moving_density: 0.0,
            stops_per_100_frames: 0.0,
            scenery: false,
            speed_scale: 1.0,
        },
    )
}

#[test]
fn road_depth_is_the_analytic_plane_depth() {
    let world = bare_road(20);
    let cam = camera(160, 48);
    for t in [0, 11] {
        assert!(
            world.camera.yaw[t].abs() > 1e-4,
            "the camera should be turning"
        );
        let frame = world.render(t, &cam, 1);
        for v in 0..cam.height {
            for u in [0, 37, 80, 159] {
                let d = frame.depth[v * cam.width + u];
                let dy = v as f32 - cam.cy;
                if dy <= 0.0 {
                    assert_eq!(d, 0.0, "({u},{v}) at or above the horizon is sky");
                    continue;
                }
                // With no pitch the road's z-depth depends on the row alone: h * fy / (v - cy).
                let want = CAMERA_HEIGHT * cam.fy / dy;
                if want < 300.0 {
                    assert!(
                        (d - want).abs() < 1e-4 * want,
                        "frame {t} pixel ({u},{v}): depth {d}, plane {want}"
                    );
                }
            }
        }
    }
}

#[test]
fn a_wall_ahead_is_at_its_distance_where_the_road_is_not_nearer() {
    use super::world::{Cuboid, Material};
    let mut world = bare_road(3);
    world.camera.yaw[1] = 0.0;
    let wall = world.camera.z[1] + 12.5;
    world.cuboids.push(Cuboid {
        min: [-100.0, -50.0, wall],
        max: [100.0, CAMERA_HEIGHT, wall + 1.0],
        material: Material::Wall {
            colour: [0.5, 0.5, 0.5],
        },
    });
    let cam = camera(96, 32);
    let frame = world.render(1, &cam, 1);
    for v in 0..cam.height {
        let dy = v as f32 - cam.cy;
        let road = if dy > 0.0 {
            CAMERA_HEIGHT * cam.fy / dy
        } else {
            f32::INFINITY
        };
        for u in 0..cam.width {
            let d = frame.depth[v * cam.width + u];
            let want = road.min(wall - world.camera.z[1]);
            assert!((d - want).abs() < 1e-3 * want, "({u},{v}): {d} vs {want}");
        }
    }
}

#[test]
fn a_seed_reproduces_the_world_and_its_frames() {
    let opts = WorldOptions {
        frames: 30,
        moving_density: 6.0,
        stops_per_100_frames: 3.0,
        scenery: true,
        speed_scale: 1.0,
    };
    let (a, b, c) = (
        World::generate(3, &opts),
        World::generate(3, &opts),
        World::generate(4, &opts),
    );
    assert_eq!(a, b);
    assert_ne!(a, c);
    let cam = camera(96, 32);
    let (fa, fb, fc) = (
        a.render(5, &cam, 2),
        b.render(5, &cam, 2),
        c.render(5, &cam, 2),
    );
    assert_eq!(fa.rgb.as_raw(), fb.rgb.as_raw());
    assert_eq!(fa.depth, fb.depth);
    assert_ne!(fa.rgb.as_raw(), fc.rgb.as_raw());
    assert!(!a.stops.is_empty(), "stops were asked for");
    for &(s, e) in &a.stops {
        for t in s + 1..=e {
            assert_eq!(
                a.camera.step_length(t),
                0.0,
                "the camera stands still at frame {t}"
            );
        }
    }
    for t in 1..a.camera.frames() {
        assert!(
            a.camera.step_length(t) <= 1.5 + 1e-3,
            "frame {t} moves too far"
        );
    }
}

fn tiny_synth(out: &Path) -> SynthOptions {
    SynthOptions {
        out: out.to_path_buf(),
        sequences: 4,
        frames: 6,
        width: 192,
        height: 64,
        seed: 1,
        moving_cars: 6.0,
        stops: 0.0,
        speed_scale: 1.0,
        val_sequences: 1,
        test_sequences: 2,
        test_stride: 2,
        supersample: 1,
        max_gt_depth: 80.0,
        overwrite: false,
    }
}

/// Static pixels of frame 2, moved into frame 3 with the written poses and depth, land where
/// frame 3's depth says they are: the files agree with each other, not only with themselves.
#[test]
fn written_poses_and_depths_agree_between_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let opts = tiny_synth(tmp.path());
    let manifest = run_synth(&opts).unwrap();
    assert_eq!(manifest.sequences.len(), 4);
    let drive = tmp.path().join(drive_folder(0));
    let poses = read_poses(&drive.join("poses.txt")).unwrap();
    assert_eq!(poses.len(), opts.frames);
    assert!(
        (poses[0][0][0] - 1.0).abs() < 1e-6,
        "poses are relative to the first camera"
    );
    let read = |t: usize| {
        let name = format!("{t:010}.png");
        let (h, w, depth) =
            read_depth_png(&drive.join("proj_depth/groundtruth/image_02").join(&name)).unwrap();
        let mask = image::open(drive.join("moving_mask/image_02").join(&name))
            .unwrap()
            .to_luma8();
        assert_eq!((w, h), (opts.width, opts.height));
        (depth, mask)
    };
    let cam = camera(opts.width, opts.height);
    let ((d2, m2), (d3, m3)) = (read(2), read(3));
    // Camera 2 to camera 3: inv(P3) * P2 (poses map camera points to first-camera points).
    let p3_inv = invert_rigid(&poses[3]);
    let rel = mul(&p3_inv, &poses[2]);
    let (mut agree, mut checked) = (0, 0);
    for v in 0..opts.height {
        for u in 0..opts.width {
            let i = v * opts.width + u;
            let z = d2[i] as f64;
            if !(1.0..=40.0).contains(&z) || m2.as_raw()[i] > 0 {
                continue;
            }
            let p = [
                (u as f64 - cam.cx as f64) / cam.fx as f64 * z,
                (v as f64 - cam.cy as f64) / cam.fy as f64 * z,
                z,
                1.0,
            ];
            let q: Vec<f64> = (0..3)
                .map(|r| (0..4).map(|k| rel[r][k] * p[k]).sum())
                .collect();
            let (u3, v3) = (
                (cam.fx as f64 * q[0] / q[2] + cam.cx as f64).round(),
                (cam.fy as f64 * q[1] / q[2] + cam.cy as f64).round(),
            );
            if u3 < 0.0 || v3 < 0.0 || u3 >= opts.width as f64 || v3 >= opts.height as f64 {
                continue;
            }
            let j = v3 as usize * opts.width + u3 as usize;
            if m3.as_raw()[j] > 0 || d3[j] == 0.0 {
                continue;
            }
            checked += 1;
            agree += ((d3[j] as f64 - q[2]).abs() < 0.03 * q[2]) as usize;
        }
    }
    assert!(checked > 2000, "only {checked} pixels checked");
    let fraction = agree as f64 / checked as f64;
    // The rest are occlusion boundaries and surfaces seen at grazing angles, where rounding to
    // the nearest pixel lands on another depth.
    assert!(fraction > 0.9, "{agree} of {checked} pixels agree");
    // The splits hold separate sequences.
    let split = |name: &str| {
        std::fs::read_to_string(tmp.path().join(format!("splits/synth/{name}_files.txt"))).unwrap()
    };
    assert!(split("train")
        .lines()
        .all(|l| l.starts_with(&drive_folder(0))));
    assert!(split("val")
        .lines()
        .all(|l| l.starts_with(&drive_folder(1))));
    assert!(split("test")
        .lines()
        .all(|l| !l.starts_with(&drive_folder(0))));
    // A second run into the same folder refuses rather than mixing two data sets.
    let err = format!("{:#}", run_synth(&opts).unwrap_err());
    assert!(err.contains("--overwrite"), "{err}");
}
