//! Rendering: one geometry pass per frame (a G-buffer of the nearest surface per pixel), then a
//! cheap shading pass per condition, so every condition shows exactly the same scene.
use super::camera::{Camera, Tiles};
use super::math::{v3, Ray, V3};
use super::noise::{fbm2, hash, normal, uniform, unit};
use super::scene::{Mat, World, MAX_DIST};
use crate::Condition;
use rayon::prelude::*;

/// The nearest surface seen through one pixel.
#[derive(Debug, Clone, Copy)]
pub struct Surf {
    /// z-depth (m); 0 for sky.
    pub z: f32,
    /// Euclidean distance from the camera (m); infinite for sky.
    pub dist: f32,
    pub pos: V3,
    pub normal: V3,
    pub albedo: V3,
    pub mat: Mat,
    /// Night-time emission (lit window, lamp bulb), 0–1.
    pub glow: f32,
    /// Unit direction of the viewing ray.
    pub view: V3,
}

impl Surf {
    fn sky(view: V3) -> Self {
        Self {
            z: 0.0,
            dist: f32::INFINITY,
            pos: V3::default(),
            normal: V3::default(),
            albedo: V3::default(),
            mat: Mat::Sky,
            glow: 0.0,
            view,
        }
    }
}

/// Traces `ray` against the ground plane and the `candidates`; `t_min` skips what lies before.
pub fn trace(world: &World, ray: &Ray, candidates: &[u32], t_min: f32) -> Surf {
    let dir_len = ray.dir.len();
    let view = ray.dir * (1.0 / dir_len);
    let t_max = MAX_DIST / dir_len;
    let mut best_t = t_max;
    let mut best: Option<(u32, V3, V3)> = None;
    for &i in candidates {
        if let Some((t, n, local)) = world.objects[i as usize].intersect(ray, t_min, best_t) {
            best_t = t;
            best = Some((i, n, local));
        }
    }
    let ground_t = if ray.dir.y < 0.0 { -ray.origin.y / ray.dir.y } else { f32::INFINITY };
    if ground_t > t_min && ground_t < best_t {
        let pos = ray.at(ground_t);
        let (mat, albedo) = world.ground(pos);
        return Surf {
            z: ground_t,
            dist: ground_t * dir_len,
            pos,
            normal: v3(0.0, 1.0, 0.0),
            albedo,
            mat,
            glow: 0.0,
            view,
        };
    }
    match best {
        Some((i, n, local)) => {
            let (mat, albedo, glow) = world.surface(&world.objects[i as usize], local, n);
            Surf {
                z: best_t,
                dist: best_t * dir_len,
                pos: ray.at(best_t),
                normal: n,
                albedo,
                mat,
                glow,
                view,
            }
        }
        None => Surf::sky(view),
    }
}

/// The G-buffer of a camera: one [`Surf`] per pixel, row-major. Rows render in parallel; the
/// result does not depend on the thread count.
pub fn gbuffer(world: &World, cam: &Camera) -> Vec<Surf> {
    let tiles = Tiles::build(world, cam);
    (0..cam.height)
        .into_par_iter()
        .flat_map_iter(|v| {
            let tiles = &tiles;
            (0..cam.width).map(move |u| trace(world, &cam.ray(u as f32, v as f32), tiles.at(u, v), 1e-4))
        })
        .collect()
}

/// What a wet road mirrors at each road pixel: the primary ray reflected at the ground is the
/// ray of the same pixel from the camera mirrored below the ground plane, so the mirrored
/// camera's tiles cull it.
pub fn reflections(world: &World, cam: &Camera, primary: &[Surf]) -> Vec<Option<Surf>> {
    let mirrored = Camera { pos: v3(cam.pos.x, -cam.pos.y, cam.pos.z), down: -cam.down, ..*cam };
    let tiles = Tiles::build(world, &mirrored);
    (0..cam.height)
        .into_par_iter()
        .flat_map_iter(|v| {
            let (tiles, mirrored) = (&tiles, &mirrored);
            (0..cam.width).map(move |u| {
                let s = &primary[(v * cam.width + u) as usize];
                s.mat
                    .is_road()
                    .then(|| trace(world, &mirrored.ray(u as f32, v as f32), tiles.at(u, v), s.z * 1.0001))
            })
        })
        .collect()
}

/// The look of a sequence: sun, fog density, wind.
#[derive(Debug, Clone, Copy)]
pub struct Look {
    pub sun: V3,
    /// Koschmieder extinction coefficient β (1/m) of the fog condition.
    pub fog_beta: f32,
    /// Rain and snow slant (px per px of fall).
    pub wind: f32,
}

impl Look {
    pub fn of_sequence(seed: u64) -> Self {
        let elevation = uniform(seed, 50, 0, 0, 0.45, 1.0);
        let azimuth = uniform(seed, 51, 0, 0, -2.5, 2.5);
        let sun = v3(azimuth.sin() * elevation.cos(), elevation.sin(), azimuth.cos() * elevation.cos())
            .normalized();
        Self { sun, fog_beta: uniform(seed, 52, 0, 0, 0.03, 0.1), wind: uniform(seed, 53, 0, 0, -0.25, 0.25) }
    }
}

/// Fog's airlight A.
pub const AIRLIGHT: V3 = v3(0.78, 0.80, 0.82);

fn sky_day(view: V3) -> V3 {
    let e = view.y.max(0.0);
    v3(0.72, 0.80, 0.90).lerp(v3(0.32, 0.50, 0.82), e.powf(0.6))
}

fn sky_overcast(view: V3) -> V3 {
    let e = view.y.max(0.0);
    v3(0.66, 0.68, 0.70).lerp(v3(0.55, 0.57, 0.60), e)
}

/// The light sources of a night frame.
pub struct NightLights {
    pub headlights: [(V3, V3); 2],
    pub lamps: Vec<V3>,
}

impl NightLights {
    pub fn new(world: &World, cam: &Camera) -> Self {
        let down_tilt = 0.07;
        let dir = (cam.forward + cam.down * down_tilt).normalized();
        let base = cam.pos + cam.down * 0.8 + cam.forward * 0.5;
        let headlights = [(base - cam.right * 0.75, dir), (base + cam.right * 0.75, dir)];
        let lamps = world.lamps.iter().map(|l| l.pos).filter(|p| (*p - cam.pos).len() < 90.0).collect();
        Self { headlights, lamps }
    }
}

fn smoothstep(e0: f32, e1: f32, x: f32) -> f32 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Lighting of a surface under clear sun.
fn shade_day(s: &Surf, sun: V3) -> V3 {
    if s.mat == Mat::Sky {
        return sky_day(s.view);
    }
    let ambient = 0.32 + 0.12 * s.normal.y.max(0.0);
    let direct = 0.82 * s.normal.dot(sun).max(0.0);
    let mut c = s.albedo * (ambient + direct);
    if matches!(s.mat, Mat::Window | Mat::CarGlass) {
        let r = s.view - s.normal * (2.0 * s.view.dot(s.normal));
        c = c + sky_day(r) * 0.25;
    }
    c
}

/// Lighting under an overcast sky (rain, snow).
fn shade_overcast(s: &Surf) -> V3 {
    if s.mat == Mat::Sky {
        return sky_overcast(s.view);
    }
    let light = 0.50 + 0.22 * s.normal.y.max(0.0);
    let mut c = s.albedo * light;
    if matches!(s.mat, Mat::Window | Mat::CarGlass) {
        c = c + sky_overcast(s.view) * 0.18;
    }
    c
}

/// Lighting at night: headlight cones, street lamps (inverse square), lit windows, bulbs.
fn shade_night(s: &Surf, lights: &NightLights) -> V3 {
    if s.mat == Mat::Sky {
        let glow = (1.0 - s.view.y.max(0.0) * 6.0).max(0.0);
        return v3(0.010, 0.012, 0.028) + v3(0.035, 0.025, 0.015) * glow;
    }
    let mut light = V3::splat(0.012);
    for (pos, dir) in &lights.headlights {
        let to = s.pos - *pos;
        let d2 = to.dot(to).max(0.25);
        let l = to * (1.0 / d2.sqrt());
        let cone = smoothstep(0.87, 0.975, l.dot(*dir));
        let lambert = (-l).dot(s.normal).max(0.0);
        light = light + v3(1.0, 0.97, 0.9) * (36.0 * cone * lambert / d2);
    }
    for lamp in &lights.lamps {
        let to = *lamp - s.pos;
        let d2 = to.dot(to).max(0.5);
        let lambert = (to * (1.0 / d2.sqrt())).dot(s.normal).max(0.0);
        light = light + v3(1.0, 0.78, 0.48) * (20.0 * lambert / d2);
    }
    let mut c = s.albedo.mul_elem(light);
    if s.glow > 0.0 {
        let tint = if s.mat == Mat::LampHead { v3(1.4, 1.3, 1.1) } else { v3(0.95, 0.78, 0.45) };
        c = c + tint * s.glow;
    }
    c
}

/// Schlick's Fresnel term of a wet surface seen along `view`.
fn wet_fresnel(view: V3) -> f32 {
    let cos = (-view.y).clamp(0.0, 1.0);
    0.06 + 0.6 * (1.0 - cos).powi(5)
}

/// Everything a frame's shading needs.
pub struct FrameContext<'a> {
    pub world: &'a World,
    pub cam: &'a Camera,
    pub look: Look,
    /// Seed of the frame's random effects (noise, streaks, flakes).
    pub frame_seed: u64,
    pub primary: &'a [Surf],
    pub reflected: Option<&'a [Option<Surf>]>,
}

/// A linear RGB image in [0, 1] (before quantisation), row-major.
pub type Linear = Vec<V3>;

/// The day-clear frame.
pub fn day_clear(ctx: &FrameContext) -> Linear {
    ctx.primary.par_iter().map(|s| shade_day(s, ctx.look.sun)).collect()
}

/// Koschmieder's law: I = J·e^(−βd) + A·(1 − e^(−βd)), with d the distance along the ray.
pub fn koschmieder(j: V3, dist: f32, beta: f32, airlight: V3) -> V3 {
    let t = if dist.is_finite() { (-beta * dist).exp() } else { 0.0 };
    j * t + airlight * (1.0 - t)
}

/// The fog frame: Koschmieder applied to the day-clear frame and its distances.
pub fn fog(ctx: &FrameContext, day: &Linear) -> Linear {
    day.par_iter()
        .zip(ctx.primary.par_iter())
        .map(|(j, s)| koschmieder(*j, s.dist, ctx.look.fog_beta, AIRLIGHT))
        .collect()
}

/// A surface after rain: darker where water soaks in.
fn soaked(s: &Surf) -> Surf {
    let mut surf = *s;
    if s.mat.is_road() {
        surf.albedo = surf.albedo * 0.55;
    } else if matches!(s.mat, Mat::Sidewalk | Mat::Curb) {
        surf.albedo = surf.albedo * 0.72;
    }
    surf
}

/// The colour of pixel `i` on a wet street: the soaked surface under `shade`, plus, on the road,
/// the mirrored scene weighted by Fresnel and a rippled film (`ripple` ∈ [1 − depth, 1]).
fn wet_pixel(
    ctx: &FrameContext,
    i: usize,
    s: &Surf,
    shade: &dyn Fn(&Surf) -> V3,
    ripple_depth: f32,
    gain: f32,
) -> V3 {
    let mut c = shade(&soaked(s));
    if let Some(Some(r)) = ctx.reflected.map(|r| &r[i]) {
        let f = wet_fresnel(s.view);
        let ripple =
            1.0 - ripple_depth + ripple_depth * fbm2(ctx.frame_seed ^ 0xC1, s.pos.x * 2.0, s.pos.z * 0.7, 2);
        c = c * (1.0 - f) + shade(r) * (f * ripple * gain);
    }
    c
}

fn night_base(ctx: &FrameContext, wet: bool) -> Linear {
    let lights = NightLights::new(ctx.world, ctx.cam);
    let shade = |s: &Surf| shade_night(s, &lights);
    let mut img: Linear = ctx
        .primary
        .par_iter()
        .enumerate()
        .map(|(i, s)| if wet { wet_pixel(ctx, i, s, &shade, 0.3, 1.6) } else { shade(s) })
        .collect();
    bloom(ctx, &lights, &mut img);
    img
}

/// Halos around the lamps' bulbs, as a lens shows them at night.
fn bloom(ctx: &FrameContext, lights: &NightLights, img: &mut Linear) {
    let cam = ctx.cam;
    let (w, h) = (cam.width as i32, cam.height as i32);
    for lamp in &lights.lamps {
        let c = cam.to_camera(*lamp);
        if c.z < 1.0 {
            continue;
        }
        let (pu, pv) = cam.project(c);
        let sigma = (cam.fx * 0.35 / c.z).max(1.0);
        let r = (sigma * 3.0) as i32;
        let (cu, cv) = (pu.round() as i32, pv.round() as i32);
        for v in (cv - r).max(0)..(cv + r + 1).min(h) {
            for u in (cu - r).max(0)..(cu + r + 1).min(w) {
                let d2 = ((u as f32 - pu).powi(2) + (v as f32 - pv).powi(2)) / (sigma * sigma);
                let i = (v * w + u) as usize;
                // Only where the lamp is not hidden behind something nearer.
                if ctx.primary[i].dist + 0.5 >= c.z {
                    img[i] = img[i] + v3(1.0, 0.8, 0.5) * (0.55 * (-0.5 * d2).exp());
                }
            }
        }
    }
}

/// Shot and read noise of a sensor pushed to high gain.
fn sensor_noise(ctx: &FrameContext, img: &mut Linear) {
    let seed = ctx.frame_seed ^ 0xD1;
    img.par_iter_mut().enumerate().for_each(|(i, c)| {
        let i = i as u64;
        let mut ch = [c.x, c.y, c.z];
        for (k, x) in ch.iter_mut().enumerate() {
            let sigma = (0.006 * x.max(0.0) + 0.00025).sqrt();
            *x += sigma * normal(seed, i, k as u64, 0);
        }
        *c = v3(ch[0], ch[1], ch[2]);
    });
}

fn desaturate(img: &mut Linear, amount: f32) {
    img.par_iter_mut().for_each(|c| {
        let l = 0.299 * c.x + 0.587 * c.y + 0.114 * c.z;
        *c = c.lerp(V3::splat(l), amount);
    });
}

/// Falling rain: thin bright slanted streaks.
fn rain_streaks(ctx: &FrameContext, img: &mut Linear, brightness: f32) {
    let (w, h) = (ctx.cam.width as i32, ctx.cam.height as i32);
    let scale = h as f32 / 192.0;
    let count = (w * h) as u64 / 150;
    let seed = ctx.frame_seed ^ 0xE1;
    for k in 0..count {
        let u0 = uniform(seed, k, 0, 0, 0.0, w as f32);
        let v0 = uniform(seed, k, 1, 0, -10.0, h as f32);
        let len = uniform(seed, k, 2, 0, 6.0, 22.0) * scale;
        let alpha = uniform(seed, k, 3, 0, 0.05, 0.16) * brightness;
        let steps = len.ceil() as i32;
        for s in 0..steps {
            let v = v0 + s as f32;
            let u = u0 + ctx.look.wind * s as f32;
            let (ui, vi) = (u.round() as i32, v.round() as i32);
            if ui >= 0 && ui < w && vi >= 0 && vi < h {
                let i = (vi * w + ui) as usize;
                img[i] = img[i].lerp(V3::splat(0.85), alpha);
            }
        }
    }
}

/// Water drops on the lens: round spots that blur what is behind them.
fn lens_droplets(ctx: &FrameContext, img: &mut Linear) {
    let (w, h) = (ctx.cam.width as i32, ctx.cam.height as i32);
    let scale = h as f32 / 192.0;
    let seed = ctx.frame_seed ^ 0xF1;
    let count = 3 + (unit(hash(seed, 0, 0, 0)) * 6.0) as u64;
    for k in 0..count {
        let cu = uniform(seed, k, 1, 0, 0.0, w as f32);
        let cv = uniform(seed, k, 2, 0, 0.0, h as f32);
        let r = uniform(seed, k, 3, 0, 3.0, 11.0) * scale;
        let blur = (r / 2.5).ceil() as i32;
        let ri = r.ceil() as i32;
        let src = img.clone();
        for v in (cv as i32 - ri).max(0)..(cv as i32 + ri + 1).min(h) {
            for u in (cu as i32 - ri).max(0)..(cu as i32 + ri + 1).min(w) {
                let d = ((u as f32 - cu).powi(2) + (v as f32 - cv).powi(2)).sqrt() / r;
                if d >= 1.0 {
                    continue;
                }
                let mut acc = V3::default();
                let mut n = 0.0;
                for dv in -blur..=blur {
                    for du in -blur..=blur {
                        let (uu, vv) = ((u + du).clamp(0, w - 1), (v + dv).clamp(0, h - 1));
                        acc = acc + src[(vv * w + uu) as usize];
                        n += 1.0;
                    }
                }
                let mask = smoothstep(1.0, 0.7, d);
                let i = (v * w + u) as usize;
                img[i] = img[i].lerp(acc * (1.08 / n), mask);
            }
        }
    }
}

/// Day-rain: overcast light, a wet road that mirrors the scene, streaks, drops on the lens.
pub fn day_rain(ctx: &FrameContext) -> Linear {
    let mut img: Linear = ctx
        .primary
        .par_iter()
        .enumerate()
        .map(|(i, s)| wet_pixel(ctx, i, s, &shade_overcast, 0.25, 1.0) * 0.82)
        .collect();
    desaturate(&mut img, 0.35);
    rain_streaks(ctx, &mut img, 1.0);
    lens_droplets(ctx, &mut img);
    img
}

/// Night: darkness with pools of light, lit windows, glowing lamps, sensor noise.
pub fn night(ctx: &FrameContext) -> Linear {
    let mut img = night_base(ctx, false);
    sensor_noise(ctx, &mut img);
    img
}

/// Night-rain: night lighting on the wet road, with streaks, drops and noise.
pub fn night_rain(ctx: &FrameContext) -> Linear {
    let mut img = night_base(ctx, true);
    rain_streaks(ctx, &mut img, 0.35);
    lens_droplets(ctx, &mut img);
    sensor_noise(ctx, &mut img);
    img
}

/// Snow: white cover on up-facing surfaces, falling flakes, low contrast.
pub fn snow(ctx: &FrameContext) -> Linear {
    let seed = ctx.world.seed ^ 0x5A;
    let mut img: Linear = ctx
        .primary
        .par_iter()
        .map(|s| {
            let mut surf = *s;
            if s.mat != Mat::Sky && s.normal.y > 0.55 {
                let n = fbm2(seed, s.pos.x * 0.9, s.pos.z * 0.9, 3);
                let threshold = if s.mat.is_road() { 0.52 } else { 0.32 };
                let cover = smoothstep(threshold, threshold + 0.12, n);
                surf.albedo = surf.albedo.lerp(v3(0.90, 0.92, 0.95), cover);
            }
            let c = shade_overcast(&surf) * 1.05;
            let c = koschmieder(c, s.dist, 0.012, v3(0.80, 0.82, 0.85));
            c * 0.62 + V3::splat(0.72 * 0.38)
        })
        .collect();
    let (w, h) = (ctx.cam.width as i32, ctx.cam.height as i32);
    let scale = h as f32 / 192.0;
    let fseed = ctx.frame_seed ^ 0x5B;
    for k in 0..(w * h) as u64 / 160 {
        let cu = uniform(fseed, k, 0, 0, 0.0, w as f32);
        let cv = uniform(fseed, k, 1, 0, 0.0, h as f32);
        let r = uniform(fseed, k, 2, 0, 0.5, 2.0) * scale;
        let a = uniform(fseed, k, 3, 0, 0.5, 0.95);
        let ri = r.ceil() as i32;
        for v in (cv as i32 - ri).max(0)..(cv as i32 + ri + 1).min(h) {
            for u in (cu as i32 - ri).max(0)..(cu as i32 + ri + 1).min(w) {
                let d = ((u as f32 - cu).powi(2) + (v as f32 - cv).powi(2)).sqrt() / r.max(0.5);
                let i = (v * w + u) as usize;
                img[i] = img[i].lerp(V3::splat(0.96), a * smoothstep(1.0, 0.3, d));
            }
        }
    }
    img
}

/// Renders `condition` (day-clear must be passed in for fog).
pub fn shade(ctx: &FrameContext, condition: Condition, day: &Linear) -> Linear {
    match condition {
        Condition::DayClear => day.clone(),
        Condition::Night => night(ctx),
        Condition::DayRain => day_rain(ctx),
        Condition::NightRain => night_rain(ctx),
        Condition::Fog => fog(ctx, day),
        Condition::Snow => snow(ctx),
    }
}

/// 8-bit RGB of a linear image.
/// The mean of each s×s block of a `width`×`height` linear image (the sensor's pixel area).
pub fn box_downsample(img: &Linear, width: u32, height: u32, s: u32) -> Linear {
    if s <= 1 {
        return img.clone();
    }
    let (w, h) = (width / s, height / s);
    let norm = 1.0 / (s * s) as f32;
    (0..h)
        .into_par_iter()
        .flat_map_iter(|v| {
            (0..w).map(move |u| {
                let mut acc = v3(0.0, 0.0, 0.0);
                for dv in 0..s {
                    let row = ((v * s + dv) * width + u * s) as usize;
                    for du in 0..s as usize {
                        acc = acc + img[row + du];
                    }
                }
                acc * norm
            })
        })
        .collect()
}

pub fn quantize(img: &Linear, width: u32, height: u32) -> image::RgbImage {
    let mut buf = Vec::with_capacity(img.len() * 3);
    for c in img {
        for x in [c.x, c.y, c.z] {
            buf.push((x.clamp(0.0, 1.0) * 255.0).round() as u8);
        }
    }
    image::RgbImage::from_raw(width, height, buf).expect("image buffer matches its size")
}
