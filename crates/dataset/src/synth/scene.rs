//! The world's geometry: a gently curving road on the ground plane Y = 0, and analytic objects
//! along it (building facades, parked cars, street lamps, trees), with procedural materials.
//!
//! The road's centre line is X = c(Z) = A·sin(2πZ/Λ + φ); a point's lateral offset from it is
//! u ≈ (X − c(Z))·cos θ(Z) with θ the local heading. Across the road (|u| in metres): two lanes
//! to 3.25 (a dashed centre line, solid edge lines), parking strips to 5.25, a curb to 5.45, the
//! sidewalk to 8.5, then grass and the buildings' lots.
use super::math::{v3, Ray, V3};
use super::noise::{fbm2, hash, uniform, unit, value2};

pub const LANE_EDGE: f32 = 3.25;
pub const ROAD_EDGE: f32 = 5.25;
pub const CURB_EDGE: f32 = 5.45;
pub const SIDEWALK_EDGE: f32 = 8.5;
/// Hits beyond this distance (m) are sky: no depth, no LiDAR return.
pub const MAX_DIST: f32 = 250.0;

/// What a surface is made of; selects its texture and how each condition lights it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mat {
    Sky,
    Road,
    Marking,
    Curb,
    Sidewalk,
    Grass,
    Facade,
    Window,
    CarBody,
    CarGlass,
    Pole,
    LampHead,
    Bark,
    Foliage,
}

impl Mat {
    /// The road surface a wet night mirrors and a LiDAR beam can glance off.
    pub fn is_road(self) -> bool {
        matches!(self, Mat::Road | Mat::Marking)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Centred box with half extents in the object's frame.
    Box {
        half: V3,
    },
    /// Vertical cylinder from its base centre.
    Cylinder {
        radius: f32,
        height: f32,
    },
    Sphere {
        radius: f32,
    },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Building,
    Car,
    Pole,
    LampHead,
    Trunk,
    Canopy,
}

/// One analytic object. Its frame: local X across the road, Y up, local Z along the road.
#[derive(Debug, Clone, Copy)]
pub struct Object {
    pub pos: V3,
    pub cos: f32,
    pub sin: f32,
    pub shape: Shape,
    pub kind: Kind,
    /// Base colour.
    pub color: V3,
    /// Per-object style bits (window grid, texture seed).
    pub style: u64,
}

impl Object {
    fn local_point(&self, p: V3) -> V3 {
        let q = p - self.pos;
        v3(self.cos * q.x - self.sin * q.z, q.y, self.sin * q.x + self.cos * q.z)
    }
    fn dir_to_local(&self, d: V3) -> V3 {
        v3(self.cos * d.x - self.sin * d.z, d.y, self.sin * d.x + self.cos * d.z)
    }
    fn normal_to_world(&self, n: V3) -> V3 {
        v3(self.cos * n.x + self.sin * n.z, n.y, -self.sin * n.x + self.cos * n.z)
    }

    /// A sphere containing the object.
    pub fn bound(&self) -> (V3, f32) {
        match self.shape {
            Shape::Box { half } => (self.pos, half.len()),
            Shape::Cylinder { radius, height } => {
                (self.pos + v3(0.0, height / 2.0, 0.0), (radius * radius + height * height / 4.0).sqrt())
            }
            Shape::Sphere { radius } => (self.pos, radius),
        }
    }

    /// The nearest intersection with `t` in (`t_min`, `t_max`): `(t, world normal, local point)`.
    pub fn intersect(&self, ray: &Ray, t_min: f32, t_max: f32) -> Option<(f32, V3, V3)> {
        match self.shape {
            Shape::Box { half } => {
                let o = self.local_point(ray.origin);
                let d = self.dir_to_local(ray.dir);
                let (mut t0, mut t1) = (t_min, t_max);
                let mut axis = 0usize;
                let mut sign = 0.0f32;
                for (i, (oi, di, hi)) in
                    [(o.x, d.x, half.x), (o.y, d.y, half.y), (o.z, d.z, half.z)].into_iter().enumerate()
                {
                    if di.abs() < 1e-12 {
                        if oi.abs() > hi {
                            return None;
                        }
                        continue;
                    }
                    let inv = 1.0 / di;
                    let (mut a, mut b) = ((-hi - oi) * inv, (hi - oi) * inv);
                    if a > b {
                        std::mem::swap(&mut a, &mut b);
                    }
                    if a > t0 {
                        t0 = a;
                        axis = i;
                        sign = -di.signum();
                    }
                    t1 = t1.min(b);
                    if t0 > t1 {
                        return None;
                    }
                }
                if sign == 0.0 {
                    return None; // the ray starts inside: no front face to hit
                }
                let mut n = V3::default();
                match axis {
                    0 => n.x = sign,
                    1 => n.y = sign,
                    _ => n.z = sign,
                }
                let local = o + d * t0;
                Some((t0, self.normal_to_world(n), local))
            }
            Shape::Cylinder { radius, height } => {
                let ox = ray.origin.x - self.pos.x;
                let oz = ray.origin.z - self.pos.z;
                let (dx, dz) = (ray.dir.x, ray.dir.z);
                let a = dx * dx + dz * dz;
                if a < 1e-12 {
                    return None;
                }
                let b = ox * dx + oz * dz;
                let c = ox * ox + oz * oz - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= t_min || t >= t_max {
                    return None;
                }
                let y = ray.origin.y + ray.dir.y * t - self.pos.y;
                if !(0.0..=height).contains(&y) {
                    return None;
                }
                let (nx, nz) = ((ox + dx * t) / radius, (oz + dz * t) / radius);
                Some((t, v3(nx, 0.0, nz), v3(nx.atan2(nz) * radius, y, 0.0)))
            }
            Shape::Sphere { radius } => {
                let o = ray.origin - self.pos;
                let a = ray.dir.dot(ray.dir);
                let b = o.dot(ray.dir);
                let c = o.dot(o) - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= t_min || t >= t_max {
                    return None;
                }
                let p = o + ray.dir * t;
                Some((t, p * (1.0 / radius), p))
            }
        }
    }
}

/// The road's shape.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Road {
    /// Lateral amplitude A of the centre line (m).
    pub amplitude: f32,
    /// Wavelength Λ (m).
    pub wavelength: f32,
    /// Phase φ (rad).
    pub phase: f32,
}

impl Road {
    pub fn center_x(&self, z: f32) -> f32 {
        self.amplitude * (std::f32::consts::TAU * z / self.wavelength + self.phase).sin()
    }
    /// dc/dZ.
    pub fn slope(&self, z: f32) -> f32 {
        let k = std::f32::consts::TAU / self.wavelength;
        self.amplitude * k * (k * z + self.phase).cos()
    }
    /// Heading θ: the angle of the tangent from +Z towards +X.
    pub fn heading(&self, z: f32) -> f32 {
        self.slope(z).atan()
    }
    /// Signed lateral offset u of a ground point (positive to the right of the direction of travel).
    pub fn lateral(&self, x: f32, z: f32) -> f32 {
        (x - self.center_x(z)) * self.heading(z).cos()
    }
    /// The world point at lateral offset `u`, height `y`, along-road coordinate `z`.
    pub fn point(&self, u: f32, y: f32, z: f32) -> V3 {
        let th = self.heading(z);
        v3(self.center_x(z) + u * th.cos(), y, z - u * th.sin())
    }
}

/// A street lamp's light.
#[derive(Debug, Clone, Copy)]
pub struct Lamp {
    pub pos: V3,
}

/// One sequence's world: the road and everything along it.
pub struct World {
    pub seed: u64,
    pub road: Road,
    pub objects: Vec<Object>,
    pub lamps: Vec<Lamp>,
}

fn facade_color(h: u64) -> V3 {
    const PALETTE: [V3; 6] = [
        v3(0.55, 0.27, 0.20), // brick
        v3(0.78, 0.70, 0.56), // sandstone
        v3(0.62, 0.62, 0.60), // concrete
        v3(0.85, 0.83, 0.78), // plaster
        v3(0.45, 0.38, 0.33), // dark brick
        v3(0.70, 0.55, 0.42), // ochre
    ];
    PALETTE[(h % PALETTE.len() as u64) as usize]
}

fn car_color(h: u64) -> V3 {
    const PALETTE: [V3; 7] = [
        v3(0.75, 0.08, 0.07),
        v3(0.10, 0.18, 0.55),
        v3(0.85, 0.85, 0.86),
        v3(0.12, 0.12, 0.13),
        v3(0.45, 0.47, 0.50),
        v3(0.10, 0.38, 0.20),
        v3(0.85, 0.70, 0.15),
    ];
    PALETTE[(h % PALETTE.len() as u64) as usize]
}

/// An object at lateral offset `u`, height `y` and along-road coordinate `z` of `road`
/// (`at = (u, y, z)`), turned with the road's heading there.
fn place(road: &Road, (u, y, z): (f32, f32, f32), shape: Shape, kind: Kind, color: V3, style: u64) -> Object {
    let th = road.heading(z);
    Object { pos: road.point(u, y, z), cos: th.cos(), sin: th.sin(), shape, kind, color, style }
}

/// One side of the road of a world of `seed`, along Z in [`z_start`, `z_end`]: where its
/// objects go.
struct Side<'r> {
    seed: u64,
    road: &'r Road,
    /// 0 on the left, 1 on the right (the hashes' key).
    index: u64,
    /// −1 on the left, 1 on the right.
    sign: f32,
    z_start: f32,
    z_end: f32,
}

impl Side<'_> {
    /// Buildings: facades with gaps and set-backs.
    fn buildings(&self, objects: &mut Vec<Object>) {
        let (seed, side_i, side) = (self.seed, self.index, self.sign);
        let mut z = self.z_start - 10.0 + uniform(seed, 10, side_i, 0, 0.0, 8.0);
        let mut i = 0u64;
        while z < self.z_end {
            let h = hash(seed, 11, side_i, i);
            let gap = if unit(hash(seed, 12, side_i, i)) < 0.3 {
                uniform(seed, 13, side_i, i, 4.0, 14.0)
            } else {
                uniform(seed, 13, side_i, i, 0.0, 1.5)
            };
            let len = uniform(seed, 14, side_i, i, 8.0, 26.0);
            let setback = if unit(hash(seed, 15, side_i, i)) < 0.35 {
                uniform(seed, 16, side_i, i, 1.0, 5.0)
            } else {
                0.0
            };
            let depth = uniform(seed, 17, side_i, i, 8.0, 14.0);
            let height = uniform(seed, 18, side_i, i, 5.0, 22.0);
            let u = side * (SIDEWALK_EDGE + 0.3 + setback + depth / 2.0);
            let cz = z + gap + len / 2.0;
            objects.push(place(
                self.road,
                (u, height / 2.0, cz),
                Shape::Box { half: v3(depth / 2.0, height / 2.0, len / 2.0) },
                Kind::Building,
                facade_color(h),
                h,
            ));
            z += gap + len;
            i += 1;
        }
    }

    /// Parked cars in the parking strip.
    fn parked_cars(&self, objects: &mut Vec<Object>) {
        let (seed, side_i, side) = (self.seed, self.index, self.sign);
        let mut z = self.z_start + uniform(seed, 20, side_i, 0, 0.0, 10.0);
        let mut i = 0u64;
        while z < self.z_end {
            let len = uniform(seed, 21, side_i, i, 3.9, 4.8);
            if unit(hash(seed, 22, side_i, i)) < 0.55 {
                let h = hash(seed, 23, side_i, i);
                let height = uniform(seed, 24, side_i, i, 1.35, 1.65);
                let u = side * uniform(seed, 25, side_i, i, 4.1, 4.4);
                objects.push(place(
                    self.road,
                    (u, height / 2.0, z + len / 2.0),
                    Shape::Box { half: v3(0.9, height / 2.0, len / 2.0) },
                    Kind::Car,
                    car_color(h),
                    h,
                ));
            }
            z += len + uniform(seed, 26, side_i, i, 1.0, 9.0);
            i += 1;
        }
    }

    /// Street lamps every 20–30 m, with a head reaching over the road; returns their Z.
    fn street_lamps(&self, objects: &mut Vec<Object>, lamps: &mut Vec<Lamp>) -> Vec<f32> {
        let (seed, side_i, side) = (self.seed, self.index, self.sign);
        let mut z = self.z_start + uniform(seed, 30, side_i, 0, 0.0, 25.0);
        let mut i = 0u64;
        let mut lamp_zs = Vec::new();
        while z < self.z_end {
            let pole_u = side * 5.75;
            objects.push(place(
                self.road,
                (pole_u, 0.0, z),
                Shape::Cylinder { radius: 0.11, height: 7.0 },
                Kind::Pole,
                v3(0.32, 0.33, 0.35),
                0,
            ));
            objects.push(place(
                self.road,
                (side * 5.1, 7.0, z),
                Shape::Box { half: v3(0.65, 0.09, 0.22) },
                Kind::LampHead,
                v3(0.3, 0.3, 0.3),
                0,
            ));
            lamps.push(Lamp { pos: self.road.point(side * 4.7, 6.85, z) });
            lamp_zs.push(z);
            z += uniform(seed, 31, side_i, i, 20.0, 30.0);
            i += 1;
        }
        lamp_zs
    }

    /// Trees on the sidewalk, away from the lamps at `lamp_zs`.
    fn trees(&self, objects: &mut Vec<Object>, lamp_zs: &[f32]) {
        let (seed, side_i, side) = (self.seed, self.index, self.sign);
        let mut z = self.z_start + uniform(seed, 40, side_i, 0, 0.0, 12.0);
        let mut i = 0u64;
        while z < self.z_end {
            if unit(hash(seed, 41, side_i, i)) < 0.6 && lamp_zs.iter().all(|lz| (lz - z).abs() > 3.5) {
                let r = uniform(seed, 42, side_i, i, 1.3, 2.2);
                let trunk = uniform(seed, 43, side_i, i, 2.4, 3.4);
                let u = side * 7.4;
                let green = v3(0.16, 0.32, 0.10).lerp(v3(0.30, 0.42, 0.14), unit(hash(seed, 44, side_i, i)));
                objects.push(place(
                    self.road,
                    (u, 0.0, z),
                    Shape::Cylinder { radius: 0.17, height: trunk + 0.5 },
                    Kind::Trunk,
                    v3(0.30, 0.22, 0.15),
                    0,
                ));
                objects.push(place(
                    self.road,
                    (u, trunk + r * 0.8, z),
                    Shape::Sphere { radius: r },
                    Kind::Canopy,
                    green,
                    hash(seed, 45, side_i, i),
                ));
            }
            z += uniform(seed, 46, side_i, i, 9.0, 18.0);
            i += 1;
        }
    }
}

impl World {
    /// Builds the world of one sequence along Z in [`z_start`, `z_end`].
    pub fn generate(seed: u64, z_start: f32, z_end: f32) -> Self {
        let road = Road {
            amplitude: uniform(seed, 1, 0, 0, 2.0, 9.0),
            wavelength: uniform(seed, 2, 0, 0, 220.0, 420.0),
            phase: uniform(seed, 3, 0, 0, 0.0, std::f32::consts::TAU),
        };
        let mut objects = Vec::new();
        let mut lamps = Vec::new();
        for (index, sign) in [(0u64, -1.0f32), (1, 1.0)] {
            let side = Side { seed, road: &road, index, sign, z_start, z_end };
            side.buildings(&mut objects);
            side.parked_cars(&mut objects);
            let lamp_zs = side.street_lamps(&mut objects, &mut lamps);
            side.trees(&mut objects, &lamp_zs);
        }
        Self { seed, road, objects, lamps }
    }

    /// The ground's material and albedo at world point `p` (on Y = 0).
    pub fn ground(&self, p: V3) -> (Mat, V3) {
        let u = self.road.lateral(p.x, p.z);
        let au = u.abs();
        let s = self.seed;
        if au < ROAD_EDGE {
            let centre_dash = au < 0.08 && (p.z.rem_euclid(9.0)) < 3.0;
            let edge_line = (LANE_EDGE - 0.08..LANE_EDGE + 0.08).contains(&au);
            if centre_dash || edge_line {
                let wear = 0.85 + 0.15 * value2(s ^ 0xA1, p.x * 3.0, p.z * 3.0);
                return (Mat::Marking, v3(0.86, 0.86, 0.82) * wear);
            }
            let grain = fbm2(s ^ 0xA2, p.x * 1.7, p.z * 1.7, 3);
            let fine = value2(s ^ 0xA3, p.x * 9.0, p.z * 9.0);
            let tone = 0.17 + 0.10 * grain + 0.05 * fine;
            // Darker tyre tracks in the lane centres.
            let track = ((au - LANE_EDGE / 2.0).abs() - 0.8).abs() < 0.35;
            let tone = if track { tone * 0.85 } else { tone };
            return (Mat::Road, v3(tone, tone, tone * 1.03));
        }
        if au < CURB_EDGE {
            return (Mat::Curb, V3::splat(0.62 + 0.08 * value2(s ^ 0xA4, p.z * 4.0, 0.0)));
        }
        if au < SIDEWALK_EDGE {
            let (a, b) = (p.z.rem_euclid(0.6), (au - CURB_EDGE).rem_euclid(0.6));
            let joint = a < 0.03 || b < 0.03;
            let tile = hash(
                s ^ 0xA5,
                (p.z / 0.6).floor() as i64 as u64,
                ((au - CURB_EDGE) / 0.6).floor() as i64 as u64,
                0,
            );
            let tone = if joint { 0.33 } else { 0.50 + 0.10 * unit(tile) };
            return (Mat::Sidewalk, v3(tone, tone * 0.98, tone * 0.94));
        }
        let n = fbm2(s ^ 0xA6, p.x * 0.8, p.z * 0.8, 3);
        let patchy = v3(0.22, 0.36, 0.12).lerp(v3(0.36, 0.32, 0.18), n);
        (Mat::Grass, patchy * (0.85 + 0.3 * value2(s ^ 0xA7, p.x * 6.0, p.z * 6.0)))
    }

    /// The material and albedo of object `obj` at its local point `local` with world normal `n`;
    /// the last value is how strongly the spot glows at night (lit windows, lamp bulbs).
    pub fn surface(&self, obj: &Object, local: V3, n: V3) -> (Mat, V3, f32) {
        match obj.kind {
            Kind::Building => {
                let Shape::Box { half } = obj.shape else { unreachable!() };
                if n.y.abs() > 0.5 {
                    return (Mat::Facade, obj.color * 0.7, 0.0);
                }
                // Along-facade coordinate: local Z on the road-facing sides, local X on the ends.
                let along = if n.y.abs() < 0.5 && (local.x.abs() - half.x).abs() < 1e-3 {
                    local.z + half.z
                } else {
                    local.x + half.x
                };
                let y = local.y + half.y;
                let spacing = 2.6 + (obj.style % 4) as f32 * 0.35;
                let floor_h = 3.0 + ((obj.style >> 3) % 3) as f32 * 0.3;
                let (cx, cy) = ((along / spacing).floor(), (y / floor_h).floor());
                let (fx, fy) = (along / spacing - cx, y / floor_h - cy);
                let ground_floor = cy < 1.0;
                let window = (0.22..0.78).contains(&fx)
                    && (0.28..0.80).contains(&fy)
                    && !(ground_floor && (obj.style >> 6).is_multiple_of(2));
                if window {
                    let cell = hash(obj.style, cx as i64 as u64, cy as i64 as u64, 7);
                    let lit = if unit(cell) < 0.35 { 0.6 + 0.4 * unit(cell >> 7) } else { 0.0 };
                    let glass = 0.10 + 0.08 * unit(cell >> 13);
                    return (Mat::Window, v3(glass, glass * 1.05, glass * 1.15), lit);
                }
                // Brick courses or plaster grain.
                let texture = if obj.style.is_multiple_of(2) {
                    let row = (y / 0.25).floor();
                    let offset = if row as i64 % 2 == 0 { 0.0 } else { 0.2 };
                    let mortar = (y.rem_euclid(0.25)) < 0.03 || ((along + offset).rem_euclid(0.4)) < 0.03;
                    if mortar {
                        0.75
                    } else {
                        0.9 + 0.2
                            * unit(hash(
                                obj.style,
                                row as i64 as u64,
                                ((along + offset) / 0.4).floor() as i64 as u64,
                                3,
                            ))
                    }
                } else {
                    0.85 + 0.25 * fbm2(obj.style, along * 1.3, y * 1.3, 3)
                };
                (Mat::Facade, obj.color * texture, 0.0)
            }
            Kind::Car => {
                let Shape::Box { half } = obj.shape else { unreachable!() };
                let y = local.y + half.y;
                let h = 2.0 * half.y;
                if y > 0.58 * h && n.y.abs() < 0.5 && (local.z.abs() < half.z * 0.75 || n.z.abs() > 0.5) {
                    return (Mat::CarGlass, v3(0.07, 0.08, 0.10), 0.0);
                }
                let wheel_band = y < 0.28 * h;
                let c = if wheel_band { v3(0.06, 0.06, 0.06) } else { obj.color };
                (Mat::CarBody, c, 0.0)
            }
            Kind::Pole => (Mat::Pole, obj.color, 0.0),
            Kind::LampHead => {
                let bulb = n.y < -0.5;
                (
                    Mat::LampHead,
                    if bulb { v3(0.9, 0.9, 0.85) } else { obj.color },
                    if bulb { 1.0 } else { 0.0 },
                )
            }
            Kind::Trunk => {
                let bark = 0.8 + 0.4 * value2(obj.style ^ 0xB1, local.x * 8.0, local.y * 2.0);
                (Mat::Bark, obj.color * bark, 0.0)
            }
            Kind::Canopy => {
                let leaf = 0.6 + 0.8 * fbm2(obj.style, local.x * 2.5 + local.z * 1.7, local.y * 2.5, 3);
                (Mat::Foliage, obj.color * leaf, 0.0)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: V3, d: V3) -> Ray {
        Ray { origin: o, dir: d }
    }

    #[test]
    fn box_cylinder_sphere_intersections_match_hand_values() {
        let b = Object {
            pos: v3(0.0, 1.0, 10.0),
            cos: 1.0,
            sin: 0.0,
            shape: Shape::Box { half: v3(1.0, 1.0, 2.0) },
            kind: Kind::Car,
            color: V3::default(),
            style: 0,
        };
        let (t, n, _) = b.intersect(&ray(v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 0.0, 100.0).unwrap();
        assert!((t - 8.0).abs() < 1e-6 && n == v3(0.0, 0.0, -1.0));
        // Rotated by 90°: the box's local Z (half 2) now lies along world X.
        let th = std::f32::consts::FRAC_PI_2;
        let r = Object { cos: th.cos(), sin: th.sin(), ..b };
        let (t, _, _) = r.intersect(&ray(v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 0.0, 100.0).unwrap();
        assert!((t - 9.0).abs() < 1e-5, "{t}");
        assert!(b.intersect(&ray(v3(5.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 0.0, 100.0).is_none());

        let c = Object { pos: v3(0.0, 0.0, 5.0), shape: Shape::Cylinder { radius: 0.5, height: 3.0 }, ..b };
        let (t, n, _) = c.intersect(&ray(v3(0.0, 1.0, 0.0), v3(0.0, 0.0, 1.0)), 0.0, 100.0).unwrap();
        assert!((t - 4.5).abs() < 1e-6 && (n.z + 1.0).abs() < 1e-6);
        assert!(c.intersect(&ray(v3(0.0, 3.5, 0.0), v3(0.0, 0.0, 1.0)), 0.0, 100.0).is_none());

        let s = Object { pos: v3(0.0, 0.0, 5.0), shape: Shape::Sphere { radius: 1.0 }, ..b };
        let (t, _, _) = s.intersect(&ray(V3::default(), v3(0.0, 0.0, 2.0)), 0.0, 100.0).unwrap();
        assert!((t - 2.0).abs() < 1e-6, "t is in units of the unnormalised direction: {t}");
    }

    #[test]
    fn road_frame_is_consistent() {
        let w = World::generate(4, 0.0, 200.0);
        for z in [0.0f32, 37.0, 120.0] {
            let p = w.road.point(2.0, 0.0, z);
            assert!((w.road.lateral(p.x, p.z) - 2.0).abs() < 0.02);
        }
        assert!(w.objects.iter().any(|o| o.kind == Kind::Building));
        assert!(w.objects.iter().any(|o| o.kind == Kind::Car));
        assert!(!w.lamps.is_empty());
    }

    #[test]
    fn trees_keep_clear_of_the_lamps() {
        // A straight road: an object's Z is its along-road coordinate.
        let road = Road { amplitude: 0.0, wavelength: 300.0, phase: 0.0 };
        let side = Side { seed: 7, road: &road, index: 1, sign: 1.0, z_start: 0.0, z_end: 300.0 };
        let lamp_zs: Vec<f32> = (0..31).map(|k| k as f32 * 10.0).collect();
        let (mut free, mut crowded) = (Vec::new(), Vec::new());
        side.trees(&mut free, &[]);
        side.trees(&mut crowded, &lamp_zs);
        let trunks = |objects: &[Object]| -> Vec<f32> {
            objects.iter().filter(|o| o.kind == Kind::Trunk).map(|o| o.pos.z).collect()
        };
        let (free, crowded) = (trunks(&free), trunks(&crowded));
        assert!(crowded.len() < free.len(), "{crowded:?} of {free:?}");
        assert!(crowded.iter().all(|z| free.contains(z)), "the lamps only remove trees");
        assert!(crowded.iter().all(|z| lamp_zs.iter().all(|lz| (lz - z).abs() > 3.5)), "{crowded:?}");
    }
}
