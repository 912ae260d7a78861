//! A 32-beam spinning LiDAR mounted above the camera, cast against the same world, its returns
//! projected into the camera as sparse ground truth — corrupted where the real one is (md4all):
//! in rain, false far returns through wet-road reflections and range drop-outs; in fog and snow,
//! spurious near returns from particles and a shorter range. By day and night it is clean.
use super::camera::{Camera, Tiles};
use super::math::{v3, Ray, V3};
use super::noise::{hash, uniform, unit};
use super::render::{trace, Look};
use super::scene::Mat;
use super::scene::World;
use crate::Condition;

pub const BEAMS: u32 = 32;
/// HDL-32E-like elevations: −30.67° to +10.67° in 32 even steps.
pub const ELEVATION_MIN_DEG: f32 = -30.67;
pub const ELEVATION_MAX_DEG: f32 = 10.67;
pub const AZIMUTH_STEP_DEG: f32 = 0.2;
/// The LiDAR sits this far above and behind the camera (m).
pub const MOUNT_UP: f32 = 0.4;
pub const MOUNT_BACK: f32 = 0.3;
pub const MAX_RANGE: f32 = 100.0;

/// The rain LiDAR's wet-road corruption: of the beams that meet the road in rain, the share that
/// glances off it and returns from whatever the mirror shows (false far), and the share that
/// returns nothing (specular drop-out). The rest are true returns.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RainLidar {
    pub false_far: f32,
    pub dropout: f32,
}

impl Default for RainLidar {
    fn default() -> Self {
        Self { false_far: 0.25, dropout: 0.20 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReturnKind {
    /// A true return from the first surface the beam met.
    Clean,
    /// A beam that glanced off the wet road and came back from whatever the mirror showed.
    FalseFar,
    /// A return from rain-, fog- or snow-borne particles close to the sensor.
    SpuriousNear,
}

/// One return as it lands in the image.
#[derive(Debug, Clone, Copy)]
pub struct Return {
    /// The point in camera coordinates (x right, y down, z forward; m).
    pub camera: V3,
    pub u: u32,
    pub v: u32,
    pub kind: ReturnKind,
    /// The material the beam first met (the wet road, for a false far return).
    pub surface: Mat,
}

/// A virtual pinhole camera at the LiDAR that covers every beam in the image's field of view, so
/// beams are culled by the same screen-space tiles as camera rays.
fn virtual_camera(cam: &Camera, az_max: f32) -> Camera {
    let f = 200.0;
    let cos_max = az_max.cos();
    let top = f * ELEVATION_MAX_DEG.to_radians().tan() / cos_max + 2.0;
    let bottom = f * (-ELEVATION_MIN_DEG).to_radians().tan() / cos_max + 2.0;
    let half_w = f * az_max.tan() + 2.0;
    let pos = cam.pos + v3(0.0, MOUNT_UP, 0.0) - cam.forward * MOUNT_BACK;
    Camera {
        pos,
        fx: f,
        fy: f,
        cx: half_w,
        cy: top,
        width: (2.0 * half_w).ceil() as u32 + 1,
        height: (top + bottom).ceil() as u32 + 1,
        ..*cam
    }
}

/// Casts the LiDAR of the frame seen by `cam` and returns what lands in the image for `condition`.
pub fn scan(
    world: &World,
    cam: &Camera,
    look: &Look,
    condition: Condition,
    frame_seed: u64,
    wet: &RainLidar,
) -> Vec<Return> {
    let az_max = ((cam.width as f32 / 2.0 + 2.0) / cam.fx).atan() + 2f32.to_radians();
    let lidar = virtual_camera(cam, az_max);
    let tiles = Tiles::build(world, &lidar);
    let rain = condition.is_rain();
    let mirrored = rain.then(|| {
        let m = Camera { pos: v3(lidar.pos.x, -lidar.pos.y, lidar.pos.z), down: -lidar.down, ..lidar };
        let t = Tiles::build(world, &m);
        (m, t)
    });
    let (max_range, near_p, near_max) = match condition {
        Condition::Fog => ((2.3 / look.fog_beta).clamp(20.0, 60.0), 0.10, 8.0),
        Condition::Snow => (55.0, 0.07, 12.0),
        _ => (MAX_RANGE, 0.0, 0.0),
    };
    let n_az = (2.0 * az_max.to_degrees() / AZIMUTH_STEP_DEG).ceil() as u32;
    let seed = frame_seed ^ 0x11DA;
    let mut out = Vec::new();
    for b in 0..BEAMS {
        let e = (ELEVATION_MIN_DEG + (ELEVATION_MAX_DEG - ELEVATION_MIN_DEG) * b as f32 / (BEAMS - 1) as f32)
            .to_radians();
        for k in 0..=n_az {
            let a = -az_max + (k as f32) * AZIMUTH_STEP_DEG.to_radians();
            let local = v3(e.cos() * a.sin(), -e.sin(), e.cos() * a.cos());
            let (pu, pv) = lidar.project(local);
            let (tu, tv) = (
                pu.round().clamp(0.0, (lidar.width - 1) as f32) as u32,
                pv.round().clamp(0.0, (lidar.height - 1) as f32) as u32,
            );
            let dir = lidar.right * local.x + lidar.down * local.y + lidar.forward * local.z;
            let ray = Ray { origin: lidar.pos, dir };
            let hit = trace(world, &ray, tiles.at(tu, tv), 1e-3);
            let beam = (b * (n_az + 1) + k) as u64;
            let r = |salt: u64| unit(hash(seed, beam, salt, condition as u64));
            let mut range = hit.dist;
            let mut kind = ReturnKind::Clean;
            if rain {
                if hit.mat.is_road() {
                    let roll = r(1);
                    if roll < wet.false_far {
                        let (m, mt) = mirrored.as_ref().expect("rain has a mirror");
                        let mdir = v3(dir.x, -dir.y, dir.z);
                        let bounced =
                            trace(world, &Ray { origin: m.pos, dir: mdir }, mt.at(tu, tv), range * 1.0001);
                        if !bounced.dist.is_finite() {
                            continue;
                        }
                        range = bounced.dist;
                        kind = ReturnKind::FalseFar;
                    } else if roll < wet.false_far + wet.dropout {
                        continue; // specular: nothing comes back
                    }
                } else if r(2) < 0.04 {
                    continue;
                }
            } else if near_p > 0.0 && r(3) < near_p {
                let near = uniform(seed, beam, 4, condition as u64, 1.2, near_max);
                if near < range {
                    range = near;
                    kind = ReturnKind::SpuriousNear;
                }
            }
            if !range.is_finite() || range > max_range {
                continue;
            }
            let point = lidar.pos + dir * range;
            let c = cam.to_camera(point);
            if c.z < 0.5 {
                continue;
            }
            let (u, v) = cam.project(c);
            let (u, v) = (u.round(), v.round());
            if u < 0.0 || v < 0.0 || u >= cam.width as f32 || v >= cam.height as f32 {
                continue;
            }
            out.push(Return { camera: c, u: u as u32, v: v as u32, kind, surface: hit.mat });
        }
    }
    out
}

/// The sparse depth map of a scan: the nearest return's z-depth per pixel, 0 elsewhere.
pub fn depth_map(returns: &[Return], width: u32, height: u32) -> Vec<f32> {
    let mut d = vec![0.0f32; (width * height) as usize];
    for r in returns {
        let i = (r.v * width + r.u) as usize;
        if d[i] == 0.0 || r.camera.z < d[i] {
            d[i] = r.camera.z;
        }
    }
    d
}
