//! Ray casting of a [`World`] frame: colour (supersampled), z-depth and moving-object mask
//! from the ray through each pixel centre.

use image::RgbImage;
use rayon::prelude::*;

use super::world::{Cuboid, Cylinder, Material, Sphere, World, CAMERA_HEIGHT, ROAD_HALF};

/// Pinhole intrinsics in pixels; pixel (u, v) has its centre at (u, v), as the networks'
/// back-projection assumes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: usize,
    pub height: usize,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
}

/// One rendered frame.
pub struct Frame {
    pub rgb: RgbImage,
    /// Depth along the optical axis in metres; 0 where the ray meets only sky.
    pub depth: Vec<f32>,
    /// Pixels on a car that moves.
    pub moving: Vec<bool>,
}

/// Rays beyond this distance see sky.
const FAR: f32 = 400.0;
/// Direction towards the sun (y down): high, ahead and to the left.
const SUN: [f32; 3] = [-0.42, -0.78, 0.46];
const SKY_ZENITH: [f32; 3] = [0.33, 0.52, 0.85];
const SKY_HORIZON: [f32; 3] = [0.78, 0.84, 0.9];

struct Hit {
    t: f32,
    normal: [f32; 3],
    material: Material,
    /// The point in the object's own frame (cars carry their texture with them).
    local: [f32; 3],
    moving: bool,
}

/// A box to test at this frame, with the offset that turns world points into local ones.
struct Placed {
    cuboid: Cuboid,
    origin: [f32; 3],
    moving: bool,
}

/// What the camera can see at one frame.
struct Scene {
    boxes: Vec<Placed>,
    cylinders: Vec<Cylinder>,
    spheres: Vec<Sphere>,
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn at(o: [f32; 3], d: [f32; 3], t: f32) -> [f32; 3] {
    [o[0] + t * d[0], o[1] + t * d[1], o[2] + t * d[2]]
}

/// Slab test: the entry distance and the normal of the entry face.
fn hit_cuboid(c: &Cuboid, o: [f32; 3], d: [f32; 3]) -> Option<(f32, [f32; 3])> {
    let (mut t0, mut t1, mut axis) = (0.0f32, f32::INFINITY, usize::MAX);
    for a in 0..3 {
        if d[a].abs() < 1e-12 {
            if o[a] < c.min[a] || o[a] > c.max[a] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[a];
        let (mut near, mut far) = ((c.min[a] - o[a]) * inv, (c.max[a] - o[a]) * inv);
        if near > far {
            std::mem::swap(&mut near, &mut far);
        }
        if near > t0 {
            t0 = near;
            axis = a;
        }
        t1 = t1.min(far);
        if t0 > t1 {
            return None;
        }
    }
    if axis == usize::MAX {
        return None; // the origin is inside
    }
    let mut n = [0.0; 3];
    n[axis] = -d[axis].signum();
    Some((t0, n))
}

/// Smallest positive root of a t^2 + b t + c = 0.
fn first_root(a: f32, b: f32, c: f32) -> Option<f32> {
    let disc = b * b - 4.0 * a * c;
    if disc < 0.0 {
        return None;
    }
    let s = disc.sqrt();
    [(-b - s) / (2.0 * a), (-b + s) / (2.0 * a)]
        .into_iter()
        .find(|t| *t > 1e-4)
}

impl World {
    /// The nearest surface along a ray (direction not normalised).
    fn trace(scene: &Scene, o: [f32; 3], d: [f32; 3]) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        let mut consider = |hit: Hit| {
            if hit.t > 0.0 && best.as_ref().is_none_or(|b| hit.t < b.t) {
                best = Some(hit);
            }
        };
        if d[1] > 0.0 {
            let t = (CAMERA_HEIGHT - o[1]) / d[1];
            consider(Hit {
                t,
                normal: [0.0, -1.0, 0.0],
                material: Material::Road,
                local: at(o, d, t),
                moving: false,
            });
        }
        for p in &scene.boxes {
            if let Some((t, normal)) = hit_cuboid(&p.cuboid, o, d) {
                let w = at(o, d, t);
                consider(Hit {
                    t,
                    normal,
                    material: p.cuboid.material,
                    local: [w[0] - p.origin[0], w[1], w[2] - p.origin[2]],
                    moving: p.moving,
                });
            }
        }
        for c in &scene.cylinders {
            let (px, pz) = (o[0] - c.x, o[2] - c.z);
            let a = d[0] * d[0] + d[2] * d[2];
            if a < 1e-12 {
                continue;
            }
            let Some(t) = first_root(
                a,
                2.0 * (px * d[0] + pz * d[2]),
                px * px + pz * pz - c.radius * c.radius,
            ) else {
                continue;
            };
            let w = at(o, d, t);
            if w[1] >= c.top && w[1] <= c.bottom {
                let (nx, nz) = ((w[0] - c.x) / c.radius, (w[2] - c.z) / c.radius);
                consider(Hit {
                    t,
                    normal: [nx, 0.0, nz],
                    material: c.material,
                    local: [nz.atan2(nx) * c.radius, w[1], 0.0],
                    moving: false,
                });
            }
        }
        for s in &scene.spheres {
            let p = [o[0] - s.centre[0], o[1] - s.centre[1], o[2] - s.centre[2]];
            let Some(t) = first_root(dot(d, d), 2.0 * dot(p, d), dot(p, p) - s.radius * s.radius)
            else {
                continue;
            };
            let w = at(o, d, t);
            let local = [w[0] - s.centre[0], w[1] - s.centre[1], w[2] - s.centre[2]];
            consider(Hit {
                t,
                normal: local.map(|v| v / s.radius),
                material: s.material,
                local,
                moving: false,
            });
        }
        best.filter(|h| h.t * dot(d, d).sqrt() < FAR)
    }

    /// The objects of frame `t` in front of the camera, the cars where they are now.
    fn scene_at(&self, t: usize) -> Scene {
        let cz = self.camera.z[t];
        let near = |z0: f32, z1: f32| z1 > cz - 2.0 && z0 < cz + FAR;
        let visible = |c: &Cuboid| near(c.min[2], c.max[2]);
        let mut boxes: Vec<Placed> = self
            .cuboids
            .iter()
            .filter(|c| visible(c))
            .map(|c| Placed {
                cuboid: *c,
                origin: [0.0; 3],
                moving: false,
            })
            .collect();
        for car in &self.cars {
            let p = car.position(t, &self.camera);
            for c in car.cuboids(p) {
                if visible(&c) {
                    boxes.push(Placed {
                        cuboid: c,
                        origin: [p[0], 0.0, p[1]],
                        moving: car.moving(),
                    });
                }
            }
        }
        Scene {
            boxes,
            cylinders: (self.cylinders.iter())
                .filter(|c| near(c.z - c.radius, c.z + c.radius))
                .copied()
                .collect(),
            spheres: (self.spheres.iter())
                .filter(|s| near(s.centre[2] - s.radius, s.centre[2] + s.radius))
                .copied()
                .collect(),
        }
    }

    /// Renders frame `t`: `supersample`^2 rays per pixel for colour, one through the centre
    /// for depth and the mask.
    pub fn render(&self, t: usize, cam: &Camera, supersample: usize) -> Frame {
        let scene = self.scene_at(t);
        let (r, c) = self.camera.pose(t);
        let ray = |u: f32, v: f32| {
            let q = [(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0];
            // Camera z is 1, so a hit's distance parameter is its depth.
            [dot(r[0], q), dot(r[1], q), dot(r[2], q)]
        };
        let s = supersample;
        let (w, h) = (cam.width, cam.height);
        let mut rgb = vec![0u8; w * h * 3];
        let mut depth = vec![0.0f32; w * h];
        let mut moving = vec![false; w * h];
        rgb.par_chunks_mut(w * 3)
            .zip(depth.par_chunks_mut(w))
            .zip(moving.par_chunks_mut(w))
            .enumerate()
            .for_each(|(v, ((rgb, depth), moving))| {
                for u in 0..w {
                    let centre = World::trace(&scene, c, ray(u as f32, v as f32));
                    depth[u] = centre.as_ref().map_or(0.0, |h| h.t);
                    moving[u] = centre.as_ref().is_some_and(|h| h.moving);
                    let mut sum = [0.0f32; 3];
                    for i in 0..s * s {
                        let du = ((i % s) as f32 + 0.5) / s as f32 - 0.5;
                        let dv = ((i / s) as f32 + 0.5) / s as f32 - 0.5;
                        let col = self.colour(&scene, c, ray(u as f32 + du, v as f32 + dv));
                        for k in 0..3 {
                            sum[k] += col[k];
                        }
                    }
                    for k in 0..3 {
                        rgb[u * 3 + k] =
                            (sum[k] / (s * s) as f32 * 255.0).round().clamp(0.0, 255.0) as u8;
                    }
                }
            });
        Frame {
            rgb: RgbImage::from_raw(w as u32, h as u32, rgb).expect("three bytes per pixel"),
            depth,
            moving,
        }
    }

    fn colour(&self, scene: &Scene, o: [f32; 3], d: [f32; 3]) -> [f32; 3] {
        let len = dot(d, d).sqrt();
        let sky = {
            let up = (-d[1] / len).clamp(0.0, 1.0).powf(0.6);
            mix(SKY_HORIZON, SKY_ZENITH, up)
        };
        let Some(hit) = World::trace(scene, o, d) else {
            return sky;
        };
        let albedo = albedo(&hit, at(o, d, hit.t), self);
        let light = 0.42 + 0.58 * dot(hit.normal, SUN).max(0.0);
        let fog = 1.0 - (-hit.t * len / 350.0).exp();
        mix(albedo.map(|a| a * light), SKY_HORIZON, fog)
    }
}

fn mix(a: [f32; 3], b: [f32; 3], w: f32) -> [f32; 3] {
    [0, 1, 2].map(|k| a[k] * (1.0 - w) + b[k] * w)
}

fn hash(x: i32, y: i32, z: i32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ (z as u32).wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h & 0xff_ffff) as f32 / 16_777_216.0
}

/// Smooth value noise in [0, 1).
fn noise(p: [f32; 3]) -> f32 {
    let f = p.map(f32::floor);
    let i = f.map(|v| v as i32);
    let w = [0, 1, 2].map(|k| {
        let t = p[k] - f[k];
        t * t * (3.0 - 2.0 * t)
    });
    let mut sum = 0.0;
    for corner in 0..8 {
        let b = [corner & 1, (corner >> 1) & 1, (corner >> 2) & 1];
        let weight: f32 = (0..3)
            .map(|k| if b[k] == 1 { w[k] } else { 1.0 - w[k] })
            .product();
        sum += weight * hash(i[0] + b[0], i[1] + b[1], i[2] + b[2]);
    }
    sum
}

/// Three octaves of noise at `scale` cycles per metre, centred on 0.
fn fbm(p: [f32; 3], scale: f32) -> f32 {
    let mut sum = 0.0;
    let mut amp = 0.5;
    let mut s = scale;
    for _ in 0..3 {
        sum += amp * (noise(p.map(|v| v * s)) - 0.5);
        amp *= 0.5;
        s *= 2.03;
    }
    sum
}

/// Grain: per-cell random values at `cell` metres, centred on 0.
fn grain(u: f32, v: f32, cell: f32, salt: i32) -> f32 {
    hash((u / cell).floor() as i32, (v / cell).floor() as i32, salt) - 0.5
}

/// The two coordinates across a face: along the wall and height, or the ground plane.
fn face_coords(normal: [f32; 3], p: [f32; 3]) -> (f32, f32) {
    if normal[0].abs() > 0.5 {
        (p[2], p[1])
    } else if normal[2].abs() > 0.5 {
        (p[0], p[1])
    } else {
        (p[0], p[2])
    }
}

fn albedo(hit: &Hit, world_point: [f32; 3], world: &World) -> [f32; 3] {
    let p = hit.local;
    let (u, v) = face_coords(hit.normal, p);
    let height = CAMERA_HEIGHT - p[1];
    let grey = |g: f32| [g, g, g];
    match hit.material {
        Material::Road => grey(road_grey(world_point, world)),
        Material::Sidewalk if hit.normal[1] < -0.5 => {
            let (tu, tv) = ((u / 0.6).floor() as i32, (v / 0.6).floor() as i32);
            let grout = (u / 0.6).fract().abs() < 0.05 || (v / 0.6).fract().abs() < 0.05;
            let g = if grout {
                0.35
            } else {
                0.55 + 0.15 * (hash(tu, tv, 3) - 0.5) + 0.2 * fbm(p, 4.0)
            };
            [g, g * 0.97, g * 0.92]
        }
        Material::Sidewalk => grey(0.7 + 0.25 * fbm(p, 6.0)),
        Material::Facade { colour, brick } => facade(colour, brick, u, v, height, p),
        Material::Wall { colour } => {
            let joint = (u / 0.4).fract() < 0.04 || (height / 0.2).fract() < 0.08;
            let s = if joint { 0.6 } else { 0.85 + 0.5 * fbm(p, 5.0) };
            colour.map(|c| c * s)
        }
        Material::CarBody { colour } => {
            let s = 0.9 + 0.15 * fbm(p, 8.0);
            // A darker stripe at the door line gives the sides some structure.
            let stripe = if (height - 0.62).abs() < 0.03 {
                0.5
            } else {
                1.0
            };
            colour.map(|c| c * s * stripe)
        }
        Material::CarGlass => {
            let g = 0.1 + 0.12 * (height - 1.0) / 0.5 + 0.08 * fbm(p, 6.0);
            [g * 0.9, g, g * 1.2]
        }
        Material::Tyre => grey(0.06 + 0.05 * fbm(p, 10.0)),
        Material::Pole => grey(if (height / 0.5).fract() < 0.1 {
            0.3
        } else {
            0.55 + 0.1 * fbm(p, 8.0)
        }),
        Material::Bark => {
            let s = 0.3 + 0.4 * fbm([u * 3.0, v * 0.5, 0.0], 6.0);
            [s, s * 0.75, s * 0.5]
        }
        Material::Leaves => {
            let s = 0.45
                + 0.7 * fbm(p, 5.0)
                + 0.25
                    * (hash(
                        (p[0] / 0.08).floor() as i32,
                        (p[1] / 0.08).floor() as i32,
                        (p[2] / 0.08).floor() as i32,
                    ) - 0.5);
            [0.25 * s, 0.55 * s, 0.18 * s]
        }
    }
}

/// The road's grey at a world point: asphalt, its lane markings, zebra crossings.
fn road_grey(world_point: [f32; 3], world: &World) -> f32 {
    let (x, z) = (world_point[0], world_point[2]);
    let mut g = 0.3 + 0.35 * fbm([x, 0.0, z], 1.3) + 0.12 * grain(x, z, 0.04, 1);
    if !world.in_crossing(z) {
        let centre = x.abs() < 0.08 && z.rem_euclid(9.0) < 3.0;
        let edge = (x.abs() - (ROAD_HALF - 2.2)).abs() < 0.09;
        if centre || edge {
            g = 0.85 + 0.1 * grain(x, z, 0.05, 2);
        }
    } else if x.abs() < ROAD_HALF && (x.rem_euclid(1.2) < 0.6) && {
        let c = world
            .crossings
            .iter()
            .map(|c| (z - c).abs())
            .fold(f32::MAX, f32::min);
        c > 3.0 && c < 4.8
    } {
        g = 0.8; // zebra crossing
    }
    g
}

/// A facade's colour at `(u, v)` on its face, `height` above the ground: windows in bays of
/// 2.8 m by storeys of 3 m, bricks or rendered plaster between them.
fn facade(colour: [f32; 3], brick: bool, u: f32, v: f32, height: f32, p: [f32; 3]) -> [f32; 3] {
    let grey = |g: f32| [g, g, g];
    let storey = height.rem_euclid(3.0);
    let bay = u.rem_euclid(2.8);
    if height > 0.6 && (0.9..2.3).contains(&storey) && (0.7..2.0).contains(&bay) {
        let frame = !(0.97..=2.23).contains(&storey) || !(0.77..=1.93).contains(&bay);
        if frame {
            return grey(0.9);
        }
        let glass = 0.12 + 0.25 * hash((u / 2.8).floor() as i32, (height / 3.0) as i32, 4);
        return [glass * 0.8, glass * 0.9, glass + 0.05 * v.fract()];
    }
    let shade = if brick {
        let row = (height / 0.075).floor();
        let offset = if row as i32 % 2 == 0 { 0.0 } else { 0.11 };
        let mortar = (height / 0.075).fract() < 0.15 || ((u + offset) / 0.22).fract() < 0.08;
        if mortar {
            1.1
        } else {
            0.75 + 0.3 * hash(((u + offset) / 0.22).floor() as i32, row as i32, 5)
        }
    } else {
        0.9 + 0.4 * fbm(p, 3.0) + 0.15 * grain(u, v, 0.03, 6)
    };
    colour.map(|c| (c * shade).min(1.0))
}
