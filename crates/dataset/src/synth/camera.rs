//! The pinhole camera, and the screen-space tiles that cull objects per pixel.
use super::math::{v3, Ray, V3};
use super::scene::{World, MAX_DIST};

/// A pinhole camera. Pixel centres sit at integer coordinates (the Monodepth2 convention), so
/// pixel (u, v) looks along `right·(u − cx)/fx + down·(v − cy)/fy + forward`: its `t` is z-depth.
#[derive(Debug, Clone, Copy)]
pub struct Camera {
    pub pos: V3,
    pub right: V3,
    pub down: V3,
    pub forward: V3,
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    pub width: u32,
    pub height: u32,
}

impl Camera {
    /// A level camera at `pos` heading `heading` (rad from +Z towards +X).
    pub fn level(pos: V3, heading: f32, [fx, fy, cx, cy]: [f32; 4], width: u32, height: u32) -> Self {
        let (s, c) = heading.sin_cos();
        Self {
            pos,
            right: v3(c, 0.0, -s),
            down: v3(0.0, -1.0, 0.0),
            forward: v3(s, 0.0, c),
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        }
    }

    /// The same camera sampling each pixel s×s times: pixel u's sub-samples k = 0…s−1 sit at
    /// u + (k + ½)/s − ½, i.e. column u·s + k of a camera with c′ = (c + ½)·s − ½ and f′ = f·s.
    pub fn supersampled(&self, s: u32) -> Self {
        if s <= 1 {
            return *self;
        }
        let k = s as f32;
        Self {
            fx: self.fx * k,
            fy: self.fy * k,
            cx: (self.cx + 0.5) * k - 0.5,
            cy: (self.cy + 0.5) * k - 0.5,
            width: self.width * s,
            height: self.height * s,
            ..*self
        }
    }

    pub fn ray(&self, u: f32, v: f32) -> Ray {
        let dir =
            self.right * ((u - self.cx) / self.fx) + self.down * ((v - self.cy) / self.fy) + self.forward;
        Ray { origin: self.pos, dir }
    }

    /// World point → camera coordinates (x right, y down, z forward).
    pub fn to_camera(&self, p: V3) -> V3 {
        let q = p - self.pos;
        v3(q.dot(self.right), q.dot(self.down), q.dot(self.forward))
    }

    /// Camera coordinates → pixel.
    pub fn project(&self, c: V3) -> (f32, f32) {
        (self.fx * c.x / c.z + self.cx, self.fy * c.y / c.z + self.cy)
    }

    /// Camera-to-world, 4×4 row-major (columns: right, down, forward, position).
    pub fn pose(&self) -> [f64; 16] {
        let (r, d, f, p) = (self.right, self.down, self.forward, self.pos);
        [r.x, d.x, f.x, p.x, r.y, d.y, f.y, p.y, r.z, d.z, f.z, p.z, 0.0, 0.0, 0.0, 1.0].map(|v| v as f64)
    }
}

pub const TILE: u32 = 8;

/// For each 8×8 tile of an image, the objects whose bounding sphere's projection covers it.
pub struct Tiles {
    pub tiles_x: u32,
    offsets: Vec<u32>,
    objects: Vec<u32>,
}

impl Tiles {
    pub fn build(world: &World, cam: &Camera) -> Self {
        let tiles_x = cam.width.div_ceil(TILE);
        let tiles_y = cam.height.div_ceil(TILE);
        let mut lists: Vec<Vec<u32>> = vec![Vec::new(); (tiles_x * tiles_y) as usize];
        for (i, obj) in world.objects.iter().enumerate() {
            let (centre, r) = obj.bound();
            let c = cam.to_camera(centre);
            if c.z + r <= 0.0 || c.z - r > MAX_DIST {
                continue;
            }
            let (u0, u1, v0, v1) = if c.z - r <= 0.05 {
                (0.0, cam.width as f32, 0.0, cam.height as f32)
            } else {
                let (zn, zf) = (c.z - r, c.z + r);
                let us = [(c.x - r) / zn, (c.x - r) / zf, (c.x + r) / zn, (c.x + r) / zf];
                let vs = [(c.y - r) / zn, (c.y - r) / zf, (c.y + r) / zn, (c.y + r) / zf];
                let (umin, umax) = us.iter().fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
                let (vmin, vmax) = vs.iter().fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
                (
                    cam.cx + cam.fx * umin,
                    cam.cx + cam.fx * umax,
                    cam.cy + cam.fy * vmin,
                    cam.cy + cam.fy * vmax,
                )
            };
            if u1 < -1.0 || v1 < -1.0 || u0 > cam.width as f32 || v0 > cam.height as f32 {
                continue;
            }
            let tx0 = ((u0 - 1.0).max(0.0) as u32 / TILE).min(tiles_x - 1);
            let tx1 = (((u1 + 1.0).max(0.0) as u32) / TILE).min(tiles_x - 1);
            let ty0 = ((v0 - 1.0).max(0.0) as u32 / TILE).min(tiles_y - 1);
            let ty1 = (((v1 + 1.0).max(0.0) as u32) / TILE).min(tiles_y - 1);
            for ty in ty0..=ty1 {
                for tx in tx0..=tx1 {
                    lists[(ty * tiles_x + tx) as usize].push(i as u32);
                }
            }
        }
        let mut offsets = Vec::with_capacity(lists.len() + 1);
        let mut objects = Vec::new();
        offsets.push(0);
        for l in lists {
            objects.extend(l);
            offsets.push(objects.len() as u32);
        }
        Self { tiles_x, offsets, objects }
    }

    /// The candidate objects of pixel (u, v).
    pub fn at(&self, u: u32, v: u32) -> &[u32] {
        let t = ((v / TILE) * self.tiles_x + u / TILE) as usize;
        &self.objects[self.offsets[t] as usize..self.offsets[t + 1] as usize]
    }
}
