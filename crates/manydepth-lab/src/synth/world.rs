//! The synthetic street: a camera trajectory with stops, and the static and moving objects of
//! one sequence, generated from a seed.
//!
//! Coordinates follow the KITTI camera: x right, y down, z forward; the road is the plane
//! y = [`CAMERA_HEIGHT`], and the street runs along z.

use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

/// Height of the camera above the road, as KITTI's (metres).
pub const CAMERA_HEIGHT: f32 = 1.65;
/// Half the width of the carriageway: two 3.5 m lanes and a 2 m parking strip each side.
pub const ROAD_HALF: f32 = 5.5;
/// The centre of the camera's (right-hand) lane.
pub const LANE: f32 = 1.75;
pub const KERB_HEIGHT: f32 = 0.15;
pub const SIDEWALK_WIDTH: f32 = 3.0;
/// Half the length of a crossroad along the street.
pub const CROSSING_HALF: f32 = 5.5;

/// What a surface is made of; the renderer turns it into a colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Material {
    Road,
    /// Sidewalk blocks: paving on top, kerb stone on the sides.
    Sidewalk,
    Facade {
        colour: [f32; 3],
        brick: bool,
    },
    Wall {
        colour: [f32; 3],
    },
    CarBody {
        colour: [f32; 3],
    },
    CarGlass,
    Tyre,
    Pole,
    Bark,
    Leaves,
}

/// An axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cuboid {
    pub min: [f32; 3],
    pub max: [f32; 3],
    pub material: Material,
}

/// A vertical cylinder standing on the road plane side (poles, trunks).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cylinder {
    pub x: f32,
    pub z: f32,
    pub radius: f32,
    /// Top and bottom heights as y values (top < bottom, y points down).
    pub top: f32,
    pub bottom: f32,
    pub material: Material,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sphere {
    pub centre: [f32; 3],
    pub radius: f32,
    pub material: Material,
}

/// How a car moves: its footprint centre at frame t is `start + velocity * t`, or it keeps a
/// varying gap ahead of the camera (a car in front at the lights).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Motion {
    Parked,
    Constant { velocity: [f32; 2] },
    Leading { gap: f32, swing: f32, period: f32 },
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Car {
    /// Footprint centre (x, z) at frame 0.
    pub start: [f32; 2],
    /// Drives along x (crossing traffic) rather than along z.
    pub across: bool,
    pub colour: [f32; 3],
    pub motion: Motion,
}

impl Car {
    pub fn moving(&self) -> bool {
        self.motion != Motion::Parked
    }

    /// Footprint centre at frame `t` of a camera trajectory.
    pub fn position(&self, t: usize, camera: &Trajectory) -> [f32; 2] {
        match self.motion {
            Motion::Parked => self.start,
            Motion::Constant { velocity } => [
                self.start[0] + velocity[0] * t as f32,
                self.start[1] + velocity[1] * t as f32,
            ],
            Motion::Leading { gap, swing, period } => {
                let phase = std::f32::consts::TAU * t as f32 / period;
                [self.start[0], camera.z[t] + gap + swing * phase.sin()]
            }
        }
    }

    /// The car's boxes (tyres, body, cabin) with its footprint centred at `at`.
    pub fn cuboids(&self, at: [f32; 2]) -> [Cuboid; 3] {
        let g = CAMERA_HEIGHT;
        let part = |length: f32, width: f32, top: f32, bottom: f32, material| {
            let (hx, hz) = if self.across {
                (length / 2.0, width / 2.0)
            } else {
                (width / 2.0, length / 2.0)
            };
            Cuboid {
                min: [at[0] - hx, g - top, at[1] - hz],
                max: [at[0] + hx, g - bottom, at[1] + hz],
                material,
            }
        };
        [
            part(3.6, 1.6, 0.35, 0.0, Material::Tyre),
            part(
                4.3,
                1.8,
                1.0,
                0.35,
                Material::CarBody {
                    colour: self.colour,
                },
            ),
            part(2.3, 1.6, 1.5, 1.0, Material::CarGlass),
        ]
    }
}

/// The camera path: position (x, z) and heading per frame; the camera stays at the
/// camera height with no pitch or roll.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub x: Vec<f32>,
    pub z: Vec<f32>,
    /// Heading about the (downward) y axis: forward is (sin yaw, 0, cos yaw).
    pub yaw: Vec<f32>,
}

impl Trajectory {
    /// The number of frames it covers.
    pub fn frames(&self) -> usize {
        self.z.len()
    }

    /// Camera-to-world rotation (row-major) and centre at frame `t`.
    pub fn pose(&self, t: usize) -> ([[f32; 3]; 3], [f32; 3]) {
        let (s, c) = self.yaw[t].sin_cos();
        (
            [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
            [self.x[t], 0.0, self.z[t]],
        )
    }

    /// Distance travelled between frames `t - 1` and `t`.
    pub fn step_length(&self, t: usize) -> f32 {
        if t == 0 {
            return 0.0;
        }
        (self.x[t] - self.x[t - 1]).hypot(self.z[t] - self.z[t - 1])
    }
}

/// Knobs of the generator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WorldOptions {
    pub frames: usize,
    /// Moving cars per 100 m of street (oncoming, overtaking and crossing together).
    pub moving_density: f32,
    /// Stops (the camera stands still while traffic moves) per 100 frames.
    pub stops_per_100_frames: f32,
    /// Static scenery (buildings, walls, parked cars, poles, trees); off gives a bare road.
    pub scenery: bool,
    /// The camera's speed relative to the default 0.5-1.5 m per frame (2: twice as far per
    /// frame, as a video at half the frame rate).
    pub speed_scale: f32,
}

/// One sequence: the camera and everything it can see.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    pub camera: Trajectory,
    /// Indices of frames where the camera is stopped.
    pub stops: Vec<(usize, usize)>,
    /// Crossroads: centres along z.
    pub crossings: Vec<f32>,
    pub cuboids: Vec<Cuboid>,
    pub cylinders: Vec<Cylinder>,
    pub spheres: Vec<Sphere>,
    pub cars: Vec<Car>,
}

fn colour(rng: &mut StdRng, saturation: f32, value: f32) -> [f32; 3] {
    let hue = rng.random::<f32>() * 6.0;
    let f = hue.fract();
    let (p, q, t) = (
        1.0 - saturation,
        1.0 - saturation * f,
        1.0 - saturation * (1.0 - f),
    );
    let rgb = match hue as u32 {
        0 => [1.0, t, p],
        1 => [q, 1.0, p],
        2 => [p, 1.0, t],
        3 => [p, q, 1.0],
        4 => [t, p, 1.0],
        _ => [1.0, p, q],
    };
    rgb.map(|c| c * value)
}

/// Stops of 10-25 frames (at most a third of the `n` frames), `per_100_frames` of them as far
/// as they fit at least 12 frames apart, in order.
fn random_stops(rng: &mut StdRng, n: usize, per_100_frames: f32) -> Vec<(usize, usize)> {
    let n_stops = (per_100_frames * n as f32 / 100.0).round() as usize;
    let mut stops: Vec<(usize, usize)> = vec![];
    for _ in 0..n_stops {
        let len = rng.random_range(10..=25usize).min(n / 3);
        if n < len + 20 {
            break;
        }
        let start = rng.random_range(8..n - len - 8);
        if stops
            .iter()
            .all(|&(s, e)| start + len + 12 < s || start > e + 12)
        {
            stops.push((start, start + len));
        }
    }
    stops.sort();
    stops
}

/// A car of a random body colour.
fn new_car(rng: &mut StdRng, start: [f32; 2], across: bool, motion: Motion) -> Car {
    Car {
        start,
        across,
        colour: colour(rng, 0.8, 0.95),
        motion,
    }
}

impl World {
    pub fn in_crossing(&self, z: f32) -> bool {
        self.crossings.iter().any(|c| (z - c).abs() < CROSSING_HALF)
    }

    pub fn generate(seed: u64, opts: &WorldOptions) -> World {
        let mut rng = StdRng::seed_from_u64(seed);
        let n = opts.frames.max(1);
        // Speed: a base in [0.5, 1.5] m/frame (times the scale) that wanders, brought to rest at
        // each stop.
        let base = rng.random_range(0.6..1.3f32);
        let wander = rng.random_range(40.0..90.0f32);
        let stops = random_stops(&mut rng, n, opts.stops_per_100_frames);
        const RAMP: f32 = 5.0;
        let speed = |t: usize| -> f32 {
            let v = (base * (1.0 + 0.25 * (t as f32 / wander).sin())).clamp(0.5, 1.5);
            let factor = stops
                .iter()
                .map(|&(s, e)| {
                    let (t, s, e) = (t as f32, s as f32, e as f32);
                    if t >= s && t <= e {
                        0.0
                    } else if t < s {
                        ((s - t) / RAMP).min(1.0)
                    } else {
                        ((t - e) / RAMP).min(1.0)
                    }
                })
                .fold(1.0f32, f32::min);
            v * factor * opts.speed_scale
        };
        // Gentle weaving in the lane: x follows a sine of z, the heading its slope.
        let (amp, wavelength, phase) = (
            rng.random_range(0.1..0.5f32),
            rng.random_range(50.0..120.0f32),
            rng.random_range(0.0..std::f32::consts::TAU),
        );
        let k = std::f32::consts::TAU / wavelength;
        let mut camera = Trajectory {
            x: vec![],
            z: vec![],
            yaw: vec![],
        };
        let mut z = 0.0f32;
        for t in 0..n {
            if t > 0 {
                z += speed(t);
            }
            camera.z.push(z);
            camera.x.push(LANE + amp * (k * z + phase).sin());
            camera.yaw.push((amp * k * (k * z + phase).cos()).atan());
        }
        let (z0, z1) = (-30.0, z + 160.0);
        // A crossroad just ahead of each stop, others now and then.
        let mut crossings: Vec<f32> = stops
            .iter()
            .map(|&(s, _)| camera.z[s] + CROSSING_HALF + rng.random_range(14.0..20.0))
            .collect();
        let mut c = rng.random_range(30.0..90.0f32);
        while c < z1 {
            if crossings.iter().all(|o| (o - c).abs() > 30.0) {
                crossings.push(c);
            }
            c += rng.random_range(90.0..200.0);
        }
        crossings.sort_by(f32::total_cmp);
        let mut world = World {
            camera,
            stops,
            crossings,
            cuboids: vec![],
            cylinders: vec![],
            spheres: vec![],
            cars: vec![],
        };
        if opts.scenery {
            world.add_scenery(&mut rng, z0, z1);
        }
        world.add_traffic(&mut rng, opts.moving_density, z0, z1);
        world
    }

    /// Street blocks between crossroads, each side.
    fn blocks(&self, z0: f32, z1: f32) -> Vec<(f32, f32)> {
        let mut edges = vec![z0];
        for c in &self.crossings {
            edges.push(c - CROSSING_HALF);
            edges.push(c + CROSSING_HALF);
        }
        edges.push(z1);
        edges
            .chunks(2)
            .filter(|p| p.len() == 2 && p[1] > p[0])
            .map(|p| (p[0], p[1]))
            .collect()
    }

    fn add_scenery(&mut self, rng: &mut StdRng, z0: f32, z1: f32) {
        for (a, b) in self.blocks(z0, z1) {
            for side in [-1.0f32, 1.0] {
                self.add_buildings(rng, side, a, b);
                self.add_sidewalk_objects(rng, side, a, b);
            }
        }
    }

    /// One side (`side` -1 left, 1 right) of the block from `a` to `b`: the sidewalk, the far
    /// buildings behind and the facades, walls and gaps along it.
    fn add_buildings(&mut self, rng: &mut StdRng, side: f32, a: f32, b: f32) {
        let g = CAMERA_HEIGHT;
        let outer = ROAD_HALF + SIDEWALK_WIDTH;
        let span = |x0: f32, x1: f32| (x0.min(x1), x0.max(x1));
        // The sidewalk: a raised block from the kerb to well behind the facades.
        let (xa, xb) = span(side * ROAD_HALF, side * 60.0);
        self.cuboids.push(Cuboid {
            min: [xa, g - KERB_HEIGHT, a],
            max: [xb, g, b],
            material: Material::Sidewalk,
        });
        // Far buildings: a backdrop behind gaps and walls.
        let mut z = a;
        while z < b {
            let len = rng.random_range(15.0..40.0f32).min(b - z);
            let (xa, xb) = span(side * 35.0, side * 45.0);
            self.cuboids.push(Cuboid {
                min: [xa, g - rng.random_range(10.0..30.0), z],
                max: [xb, g - KERB_HEIGHT, z + len],
                material: Material::Facade {
                    colour: colour(rng, 0.25, 0.75),
                    brick: false,
                },
            });
            z += len;
        }
        // Facades, walls and gaps along the block.
        let mut z = a + rng.random_range(0.0..3.0);
        while z < b - 2.0 {
            let len = rng.random_range(6.0..22.0f32).min(b - z);
            let setback = rng.random_range(0.0..3.0f32);
            match rng.random_range(0..10) {
                0..=5 => {
                    let depth = rng.random_range(8.0..16.0f32);
                    let (xa, xb) = span(side * (outer + setback), side * (outer + setback + depth));
                    self.cuboids.push(Cuboid {
                        min: [xa, g - rng.random_range(5.0..18.0), z],
                        max: [xb, g - KERB_HEIGHT, z + len],
                        material: Material::Facade {
                            colour: colour(rng, 0.45, 0.85),
                            brick: rng.random_bool(0.5),
                        },
                    });
                }
                6..=7 => {
                    let (xa, xb) = span(side * (outer + setback), side * (outer + setback + 0.3));
                    self.cuboids.push(Cuboid {
                        min: [xa, g - rng.random_range(1.0..2.5), z],
                        max: [xb, g - KERB_HEIGHT, z + len],
                        material: Material::Wall {
                            colour: colour(rng, 0.2, 0.8),
                        },
                    });
                }
                _ => {}
            }
            z += len + rng.random_range(0.0..4.0);
        }
    }

    /// The poles, trees and parked cars of one side of a block.
    fn add_sidewalk_objects(&mut self, rng: &mut StdRng, side: f32, a: f32, b: f32) {
        let g = CAMERA_HEIGHT;
        // Poles and trees on the sidewalk.
        let mut z = a + rng.random_range(2.0..10.0);
        while z < b - 1.0 {
            let x = side * (ROAD_HALF + 0.7);
            if rng.random_bool(0.5) {
                self.cylinders.push(Cylinder {
                    x,
                    z,
                    radius: 0.09,
                    top: g - rng.random_range(4.0..7.0),
                    bottom: g - KERB_HEIGHT,
                    material: Material::Pole,
                });
            } else {
                let trunk = rng.random_range(2.0..3.5f32);
                let radius = rng.random_range(1.2..2.4f32);
                self.cylinders.push(Cylinder {
                    x,
                    z,
                    radius: 0.18,
                    top: g - trunk - radius * 0.5,
                    bottom: g - KERB_HEIGHT,
                    material: Material::Bark,
                });
                self.spheres.push(Sphere {
                    centre: [x + side * 0.3, g - trunk - radius, z],
                    radius,
                    material: Material::Leaves,
                });
            }
            z += rng.random_range(6.0..20.0);
        }
        // Parked cars in the parking strip.
        let mut z = a + rng.random_range(1.0..8.0);
        while z < b - 3.0 {
            if rng.random_bool(0.6) {
                self.cars.push(Car {
                    start: [side * (ROAD_HALF - 1.0), z + 2.2],
                    across: false,
                    colour: colour(rng, 0.7, 0.9),
                    motion: Motion::Parked,
                });
            }
            z += rng.random_range(5.0..9.0);
        }
    }

    fn add_traffic(&mut self, rng: &mut StdRng, density: f32, z0: f32, z1: f32) {
        let count = (density * (z1 - z0) / 100.0).round() as usize;
        let mut cars: Vec<Car> = (0..count)
            .filter_map(|i| self.moving_car(rng, i % 3, z0, z1))
            .collect();
        // Traffic crossing in front of the camera while it waits at each stop.
        for &(s, e) in &self.stops.clone() {
            let cz = self
                .crossings
                .iter()
                .copied()
                .find(|c| *c > self.camera.z[s])
                .unwrap_or(self.camera.z[s] + 12.0);
            for k in 0..2 {
                let dir = if k == 0 { 1.0 } else { -1.0 };
                let v = dir * rng.random_range(0.6..1.1f32);
                let t_cross = rng.random_range(s as f32..e as f32);
                let lane = cz + dir * LANE;
                cars.push(new_car(
                    rng,
                    [-v * t_cross, lane],
                    true,
                    Motion::Constant { velocity: [v, 0.0] },
                ));
            }
        }
        // Half the sequences follow a car at the lights.
        if density > 0.0 && rng.random_bool(0.5) {
            let motion = Motion::Leading {
                gap: rng.random_range(7.0..10.0),
                swing: rng.random_range(1.0..3.0),
                period: rng.random_range(40.0..90.0),
            };
            cars.push(new_car(rng, [LANE, 0.0], false, motion));
        }
        self.cars.extend(cars);
    }

    /// A moving car of one of three kinds: oncoming in the other lane (0), driving away ahead
    /// of the camera (1), crossing at a crossroad while the sequence passes (2; none where the
    /// street has no crossroad).
    fn moving_car(&self, rng: &mut StdRng, kind: usize, z0: f32, z1: f32) -> Option<Car> {
        let n = self.camera.frames();
        Some(match kind {
            0 => {
                let v = rng.random_range(0.6..1.4f32);
                let z = rng.random_range(z0..z1) + v * n as f32 * 0.5;
                let velocity = [0.0, -v];
                new_car(rng, [-LANE, z], false, Motion::Constant { velocity })
            }
            1 => {
                let v = rng.random_range(1.6..2.2f32);
                let z = rng.random_range(25.0..(z1 - z0).max(26.0));
                new_car(
                    rng,
                    [LANE, z],
                    false,
                    Motion::Constant { velocity: [0.0, v] },
                )
            }
            _ => {
                let i = rng.random_range(0..self.crossings.len().max(1));
                let &cz = self.crossings.get(i)?;
                let dir = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                let v = dir * rng.random_range(0.5..1.2f32);
                let t_cross = rng.random_range(0.0..n as f32);
                let lane = if dir > 0.0 { cz + LANE } else { cz - LANE };
                let motion = Motion::Constant { velocity: [v, 0.0] };
                new_car(rng, [-v * t_cross, lane], true, motion)
            }
        })
    }
}
