//! The fixed external depth camera: ray casting, sensor noise, segmentation, RGB, point clouds.
//!
//! Every frame the scene's colliders are flattened into analytic [`Primitive`]s (boxes,
//! cylinders, spheres with their poses and entity labels). Each pixel's ray is intersected with
//! the primitives whose projected bounding rectangle covers the pixel (16x16-pixel tiles), so a
//! 320x288 frame costs about one table test plus a few small-object tests per pixel. The hit
//! gives depth along the optical axis, the entity label (segmentation comes from the renderer)
//! and the surface normal (for grazing-angle dropout and RGB shading).
//!
//! Noise (Azure-Kinect-like): Gaussian depth noise with sigma growing with z^2, flying pixels at
//! depth edges (a depth between both sides), random and grazing-angle dropout; segmentation
//! noise flips mask-edge pixels to the neighbouring label and occasionally loses an entity's
//! whole mask for a frame.

use rand::Rng;
use rand_distr::{Distribution, StandardNormal};
#[cfg(test)]
use rapier3d::math::Rot3;
use rapier3d::math::{Pose, Vec3};

use crate::scenario::{CameraConfig, NoiseConfig, SamplingConfig};

/// Label of background and distractor points.
pub const BACKGROUND: u8 = 255;

/// Shape of a primitive in its local frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PrimitiveShape {
    /// Axis-aligned box with half extents.
    Box(Vec3),
    /// Cylinder along the local y axis (parry's convention): half height, radius.
    Cylinder(f32, f32),
    /// Sphere of radius.
    Sphere(f32),
}

/// One renderable solid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Primitive {
    /// Local-to-world pose.
    pub pose: Pose,
    /// Geometry.
    pub shape: PrimitiveShape,
    /// Entity label (spec index) or [`BACKGROUND`].
    pub label: u8,
    /// RGB albedo, 0..1.
    pub color: [f32; 3],
}

impl Primitive {
    /// Ray-primitive intersection: distance along the (unit) ray and world normal.
    pub fn intersect(&self, origin: Vec3, dir: Vec3) -> Option<(f32, Vec3)> {
        let o = self.pose.inverse_transform_point(origin);
        let d = self.pose.inverse_transform_vector(dir);
        let (t, n) = match self.shape {
            PrimitiveShape::Box(half) => intersect_box(o, d, half)?,
            PrimitiveShape::Cylinder(half_height, radius) => {
                intersect_cylinder(o, d, half_height, radius)?
            }
            PrimitiveShape::Sphere(radius) => intersect_sphere(o, d, radius)?,
        };
        Some((t, self.pose.transform_vector(n)))
    }

    fn world_corners(&self) -> [Vec3; 8] {
        let half = match self.shape {
            PrimitiveShape::Box(half) => half,
            PrimitiveShape::Cylinder(h, r) => Vec3::new(r, h, r),
            PrimitiveShape::Sphere(r) => Vec3::splat(r),
        };
        let mut corners = [Vec3::ZERO; 8];
        for (i, corner) in corners.iter_mut().enumerate() {
            let sign = |bit: usize| if i & bit == 0 { -1.0 } else { 1.0 };
            *corner = self.pose.transform_point(Vec3::new(
                sign(1) * half.x,
                sign(2) * half.y,
                sign(4) * half.z,
            ));
        }
        corners
    }
}

/// A primitive prepared for one frame: the camera origin in its local frame, its inverse
/// rotation as rows, and its pixel rectangle, so each ray costs one 3x3 product and the test.
struct Prepared {
    rows: [Vec3; 3],
    origin: Vec3,
    shape: PrimitiveShape,
    rect: [f32; 4],
}

impl Prepared {
    fn new(primitive: &Primitive, camera_origin: Vec3, rect: [f32; 4]) -> Prepared {
        let inverse = primitive.pose.rotation.inverse();
        Prepared {
            rows: [inverse * Vec3::X, inverse * Vec3::Y, inverse * Vec3::Z],
            origin: primitive.pose.inverse_transform_point(camera_origin),
            shape: primitive.shape,
            rect,
        }
    }

    /// Distance and local normal of the hit of the world direction `dir` from the camera.
    #[inline]
    fn intersect(&self, dir: Vec3) -> Option<(f32, Vec3)> {
        // rows hold the world axes expressed locally, so local d = sum of dir components times rows.
        let d = self.rows[0] * dir.x + self.rows[1] * dir.y + self.rows[2] * dir.z;
        match self.shape {
            PrimitiveShape::Box(half) => intersect_box(self.origin, d, half),
            PrimitiveShape::Cylinder(half_height, radius) => {
                intersect_cylinder(self.origin, d, half_height, radius)
            }
            PrimitiveShape::Sphere(radius) => intersect_sphere(self.origin, d, radius),
        }
    }
}

fn intersect_box(o: Vec3, d: Vec3, half: Vec3) -> Option<(f32, Vec3)> {
    let mut t_near = f32::NEG_INFINITY;
    let mut t_far = f32::INFINITY;
    let mut normal = Vec3::ZERO;
    for axis in 0..3 {
        let (oa, da, ha) = (o[axis], d[axis], half[axis]);
        if da.abs() < 1e-12 {
            if oa.abs() > ha {
                return None;
            }
            continue;
        }
        let inverse = 1.0 / da;
        let (mut t0, mut t1) = ((-ha - oa) * inverse, (ha - oa) * inverse);
        let mut n = Vec3::ZERO;
        n[axis] = -da.signum();
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
        }
        if t0 > t_near {
            t_near = t0;
            normal = n;
        }
        t_far = t_far.min(t1);
        if t_near > t_far {
            return None;
        }
    }
    (t_near > 0.0).then_some((t_near, normal))
}

fn intersect_cylinder(o: Vec3, d: Vec3, half_height: f32, radius: f32) -> Option<(f32, Vec3)> {
    let mut best: Option<(f32, Vec3)> = None;
    let mut consider = |t: f32, n: Vec3| {
        if t > 0.0 && best.is_none_or(|(bt, _)| t < bt) {
            best = Some((t, n));
        }
    };
    // Side: (ox + t dx)^2 + (oz + t dz)^2 = r^2.
    let a = d.x * d.x + d.z * d.z;
    if a > 1e-12 {
        let b = 2.0 * (o.x * d.x + o.z * d.z);
        let c = o.x * o.x + o.z * o.z - radius * radius;
        let disc = b * b - 4.0 * a * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / (2.0 * a);
            let p = o + d * t;
            if p.y.abs() <= half_height {
                consider(t, Vec3::new(p.x, 0.0, p.z) / radius);
            }
        }
    }
    // Caps.
    if d.y.abs() > 1e-12 {
        for cap in [-half_height, half_height] {
            let t = (cap - o.y) / d.y;
            let p = o + d * t;
            if p.x * p.x + p.z * p.z <= radius * radius {
                consider(t, Vec3::new(0.0, cap.signum(), 0.0));
            }
        }
    }
    best
}

fn intersect_sphere(o: Vec3, d: Vec3, radius: f32) -> Option<(f32, Vec3)> {
    let b = o.dot(d);
    let c = o.length_squared() - radius * radius;
    let disc = b * b - c;
    if disc < 0.0 {
        return None;
    }
    let t = -b - disc.sqrt();
    (t > 0.0).then(|| (t, (o + d * t) / radius))
}

/// A pinhole camera pose and intrinsics.
#[derive(Clone, Copy, Debug)]
pub struct Pinhole {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    fx: f32,
    fy: f32,
    cx: f32,
    cy: f32,
    origin: Vec3,
    forward: Vec3,
    right: Vec3,
    down: Vec3,
}

impl Pinhole {
    /// The depth camera of `config`.
    pub fn depth(config: &CameraConfig) -> Pinhole {
        Pinhole::new(config, config.width, config.height)
    }

    /// The RGB camera: same pose, intrinsics scaled to the RGB size.
    pub fn rgb(config: &CameraConfig) -> Pinhole {
        Pinhole::new(config, config.rgb_width, config.rgb_height)
    }

    fn new(config: &CameraConfig, width: usize, height: usize) -> Pinhole {
        let sx = width as f32 / config.width as f32;
        let sy = height as f32 / config.height as f32;
        let origin = Vec3::from(config.position);
        let forward = (Vec3::from(config.look_at) - origin).normalize();
        let right = forward.cross(Vec3::Z).normalize();
        let down = forward.cross(right).normalize();
        Pinhole {
            width,
            height,
            fx: config.fx * sx,
            fy: config.fy * sy,
            cx: config.cx * sx,
            cy: config.cy * sy,
            origin,
            forward,
            right,
            down,
        }
    }

    /// Unnormalised ray direction through pixel centre (u, v), scaled so that its component
    /// along the optical axis is 1 (so a point at depth z is `origin + z * ray`).
    fn pixel_ray(&self, u: f32, v: f32) -> Vec3 {
        self.forward
            + self.right * ((u - self.cx) / self.fx)
            + self.down * ((v - self.cy) / self.fy)
    }

    /// The base-frame point at depth `z` (along the optical axis) seen at pixel (u, v).
    pub fn back_project(&self, u: usize, v: usize, z: f32) -> Vec3 {
        self.origin + self.pixel_ray(u as f32 + 0.5, v as f32 + 0.5) * z
    }

    /// Pixel coordinates of a world point, or `None` behind the camera.
    fn project(&self, p: Vec3) -> Option<(f32, f32)> {
        let rel = p - self.origin;
        let z = rel.dot(self.forward);
        if z <= 1e-3 {
            return None;
        }
        Some((
            self.cx + self.fx * rel.dot(self.right) / z,
            self.cy + self.fy * rel.dot(self.down) / z,
        ))
    }
}

/// A rendered frame before noise: z depth (0 = no return), label and the cosine between the
/// surface normal and the view ray.
#[derive(Clone, Debug, Default)]
pub struct RawFrame {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Depth along the optical axis (m), 0 where nothing was hit.
    pub depth: Vec<f32>,
    /// Entity label per pixel.
    pub label: Vec<u8>,
    /// |cos| of incidence per pixel.
    pub incidence: Vec<f32>,
    /// World surface normal per pixel (zero where nothing was hit).
    pub normal: Vec<Vec3>,
    /// Index of the primitive hit (for shading), `u32::MAX` for none.
    pub hit: Vec<u32>,
}

const TILE: usize = 16;

/// Ray casts every pixel of `camera` against `primitives`.
pub fn render(camera: &Pinhole, primitives: &[Primitive], max_range: f32) -> RawFrame {
    render_over(camera, None, primitives, 0, max_range)
}

/// Renders the primitives from `first` on over `base` (a frame of `primitives[..first]`, or an
/// empty frame): only the tiles those primitives cover are ray cast, and a pixel keeps the base
/// hit when it is nearer. Hit indices refer to `primitives`.
pub fn render_over(
    camera: &Pinhole,
    base: Option<&RawFrame>,
    primitives: &[Primitive],
    first: usize,
    max_range: f32,
) -> RawFrame {
    let (w, h) = (camera.width, camera.height);
    let tiles_x = w.div_ceil(TILE);
    let tiles_y = h.div_ceil(TILE);
    let mut bins: Vec<Vec<u32>> = vec![Vec::new(); tiles_x * tiles_y];
    let mut prepared = Vec::with_capacity(primitives.len());
    for (index, primitive) in primitives.iter().enumerate() {
        let corners = primitive.world_corners();
        let projected: Option<Vec<(f32, f32)>> =
            corners.iter().map(|&c| camera.project(c)).collect();
        let rect = match projected {
            // A corner behind the camera: the primitive may cover anything.
            None => [
                f32::NEG_INFINITY,
                f32::INFINITY,
                f32::NEG_INFINITY,
                f32::INFINITY,
            ],
            Some(points) => [
                points.iter().map(|p| p.0).fold(f32::INFINITY, f32::min) - 1.0,
                points.iter().map(|p| p.0).fold(f32::NEG_INFINITY, f32::max) + 1.0,
                points.iter().map(|p| p.1).fold(f32::INFINITY, f32::min) - 1.0,
                points.iter().map(|p| p.1).fold(f32::NEG_INFINITY, f32::max) + 1.0,
            ],
        };
        prepared.push(Prepared::new(primitive, camera.origin, rect));
        if index < first
            || rect[1] < 0.0
            || rect[3] < 0.0
            || rect[0] >= w as f32
            || rect[2] >= h as f32
        {
            continue;
        }
        let tile = |x: f32, n: usize| ((x.clamp(0.0, 1e6) as usize) / TILE).min(n - 1);
        for ty in tile(rect[2], tiles_y)..=tile(rect[3], tiles_y) {
            for tx in tile(rect[0], tiles_x)..=tile(rect[1], tiles_x) {
                bins[ty * tiles_x + tx].push(index as u32);
            }
        }
    }

    let mut frame = match base {
        Some(base) => base.clone(),
        None => RawFrame {
            width: w,
            height: h,
            depth: vec![0.0; w * h],
            label: vec![BACKGROUND; w * h],
            incidence: vec![0.0; w * h],
            normal: vec![Vec3::ZERO; w * h],
            hit: vec![u32::MAX; w * h],
        },
    };
    for ty in 0..tiles_y {
        for tx in 0..tiles_x {
            let bin = &bins[ty * tiles_x + tx];
            if bin.is_empty() {
                continue;
            }
            for v in ty * TILE..((ty + 1) * TILE).min(h) {
                let vf = v as f32 + 0.5;
                for u in tx * TILE..((tx + 1) * TILE).min(w) {
                    let uf = u as f32 + 0.5;
                    let i = v * w + u;
                    let ray = camera.pixel_ray(uf, vf);
                    let scale = ray.length();
                    let dir = ray / scale;
                    // The base hit stays unless something is nearer.
                    let base_t = if frame.hit[i] == u32::MAX {
                        f32::INFINITY
                    } else {
                        frame.depth[i] * scale
                    };
                    let mut best = (base_t, Vec3::ZERO, u32::MAX);
                    for &index in bin {
                        let p = &prepared[index as usize];
                        if uf < p.rect[0] || uf > p.rect[1] || vf < p.rect[2] || vf > p.rect[3] {
                            continue;
                        }
                        if let Some((t, n)) = p.intersect(dir)
                            && t < best.0
                        {
                            best = (t, n, index);
                        }
                    }
                    let z = best.0 / scale;
                    if best.2 != u32::MAX && z <= max_range {
                        let primitive = &primitives[best.2 as usize];
                        let normal = primitive.pose.transform_vector(best.1);
                        frame.depth[i] = z;
                        frame.label[i] = primitive.label;
                        frame.incidence[i] = normal.dot(dir).abs();
                        frame.normal[i] = normal;
                        frame.hit[i] = best.2;
                    }
                }
            }
        }
    }
    frame
}

/// A camera that renders the static part of a scene once and then only what moves.
#[derive(Clone, Debug)]
pub struct CachedRenderer {
    /// The camera.
    pub camera: Pinhole,
    background: Option<(usize, RawFrame)>,
}

impl CachedRenderer {
    /// A renderer for `camera` with an empty cache.
    pub fn new(camera: Pinhole) -> CachedRenderer {
        CachedRenderer {
            camera,
            background: None,
        }
    }

    /// Renders `primitives`, of which the first `static_count` never move (they are rendered on
    /// the first call only).
    pub fn render(
        &mut self,
        primitives: &[Primitive],
        static_count: usize,
        max_range: f32,
    ) -> RawFrame {
        let camera = self.camera;
        let (_, background) = self.background.get_or_insert_with(|| {
            (
                static_count,
                render_over(&camera, None, &primitives[..static_count], 0, max_range),
            )
        });
        render_over(
            &camera,
            Some(background),
            primitives,
            static_count,
            max_range,
        )
    }
}

/// Applies depth and segmentation noise in place.
pub fn add_noise(
    frame: &mut RawFrame,
    noise: &NoiseConfig,
    entity_count: usize,
    rng: &mut impl Rng,
) {
    let (w, h) = (frame.width, frame.height);
    let clean = frame.depth.clone();
    let labels = frame.label.clone();
    let neighbours = |i: usize| {
        let (u, v) = (i % w, i / w);
        let mut out = [usize::MAX; 4];
        if u > 0 {
            out[0] = i - 1;
        }
        if u + 1 < w {
            out[1] = i + 1;
        }
        if v > 0 {
            out[2] = i - w;
        }
        if v + 1 < h {
            out[3] = i + w;
        }
        out
    };
    for i in 0..w * h {
        let z = clean[i];
        if z <= 0.0 {
            continue;
        }
        // Flying pixel: at a depth edge the sensor mixes both sides.
        let edge = neighbours(i)
            .into_iter()
            .filter(|&j| j != usize::MAX && clean[j] > 0.0 && (clean[j] - z).abs() > 0.03)
            .max_by(|&a, &b| (clean[a] - z).abs().total_cmp(&(clean[b] - z).abs()));
        let mut depth = z;
        if let Some(j) = edge
            && rng.random::<f32>() < noise.flying_pixel_prob
        {
            depth = z + (clean[j] - z) * rng.random_range(0.15..0.85);
        }
        let sigma = noise.depth_sigma_at_1m * depth * depth;
        let gaussian: f32 = StandardNormal.sample(rng);
        depth += sigma * gaussian;
        let dropout = noise.dropout_prob + noise.grazing_dropout * (1.0 - frame.incidence[i]);
        if rng.random::<f32>() < dropout {
            depth = 0.0;
        }
        frame.depth[i] = depth.max(0.0);
    }
    // Segmentation noise: mask edges erode or dilate into the neighbouring label.
    for i in 0..w * h {
        let other = neighbours(i)
            .into_iter()
            .find(|&j| j != usize::MAX && labels[j] != labels[i]);
        if let Some(j) = other
            && rng.random::<f32>() < noise.mask_edge_flip_prob
        {
            frame.label[i] = labels[j];
        }
    }
    for entity in 0..entity_count.min(usize::from(BACKGROUND)) {
        if rng.random::<f32>() < noise.mask_loss_prob {
            for label in frame
                .label
                .iter_mut()
                .filter(|l| usize::from(**l) == entity)
            {
                *label = BACKGROUND;
            }
        }
    }
}

/// Back-projects valid pixels, crops to the workspace and samples a fixed count, stratified by
/// label: each entity keeps up to `entity_quota` points (all when fewer), background fills the
/// rest; with too few points in total the sample repeats points.
pub fn sample_point_cloud(
    frame: &RawFrame,
    camera: &Pinhole,
    sampling: &SamplingConfig,
    rng: &mut impl Rng,
) -> (Vec<[f32; 3]>, Vec<u8>) {
    let min = Vec3::from(sampling.workspace_min);
    let max = Vec3::from(sampling.workspace_max);
    let mut by_label: Vec<Vec<[f32; 3]>> = vec![Vec::new(); 256];
    for v in 0..frame.height {
        for u in 0..frame.width {
            let i = v * frame.width + u;
            if frame.depth[i] <= 0.0 {
                continue;
            }
            let p = camera.back_project(u, v, frame.depth[i]);
            if p.cmpge(min).all() && p.cmple(max).all() {
                by_label[usize::from(frame.label[i])].push(p.to_array());
            }
        }
    }
    let n = sampling.points_per_frame;
    let mut points = Vec::with_capacity(n);
    let mut labels = Vec::with_capacity(n);
    // Entities first (label order), each up to its quota, without replacement.
    for (label, candidates) in by_label
        .iter_mut()
        .enumerate()
        .take(usize::from(BACKGROUND))
    {
        let take = candidates
            .len()
            .min(sampling.entity_quota)
            .min(n - points.len());
        partial_shuffle(candidates, take, rng);
        for p in &candidates[..take] {
            points.push(*p);
            labels.push(label as u8);
        }
    }
    let background = &mut by_label[usize::from(BACKGROUND)];
    let take = background.len().min(n - points.len());
    partial_shuffle(background, take, rng);
    for p in &background[..take] {
        points.push(*p);
        labels.push(BACKGROUND);
    }
    // Too few returns (e.g. an occluded, cropped view): repeat sampled points.
    let have = points.len();
    while points.len() < n {
        if have == 0 {
            points.push([0.0; 3]);
            labels.push(BACKGROUND);
        } else {
            let j = rng.random_range(0..have);
            points.push(points[j]);
            labels.push(labels[j]);
        }
    }
    (points, labels)
}

fn partial_shuffle<T>(items: &mut [T], take: usize, rng: &mut impl Rng) {
    for i in 0..take {
        let j = rng.random_range(i..items.len());
        items.swap(i, j);
    }
}

/// Shaded RGB image (Lambert with a light from above and behind the camera).
pub fn shade_rgb(frame: &RawFrame, primitives: &[Primitive]) -> Vec<u8> {
    let light = Vec3::new(0.3, 0.2, 1.0).normalize();
    let mut rgb = vec![0u8; frame.width * frame.height * 3];
    for v in 0..frame.height {
        for u in 0..frame.width {
            let i = v * frame.width + u;
            let color = if frame.hit[i] == u32::MAX {
                [0.18, 0.18, 0.2]
            } else {
                let lambert = frame.normal[i].dot(light).abs();
                let k = 0.35 + 0.65 * lambert;
                primitives[frame.hit[i] as usize].color.map(|c| c * k)
            };
            for (channel, value) in color.iter().enumerate() {
                rgb[i * 3 + channel] = (value.clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    rgb
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn looking_down() -> CameraConfig {
        CameraConfig {
            width: 64,
            height: 48,
            fx: 60.0,
            fy: 60.0,
            cx: 32.0,
            cy: 24.0,
            position: [0.0, 0.0, 1.0],
            look_at: [0.001, 0.0, 0.0],
            ..CameraConfig::default()
        }
    }

    #[test]
    fn a_box_at_a_known_distance_gives_the_right_depth_and_points() {
        let config = looking_down();
        let camera = Pinhole::depth(&config);
        // Box top face at z = 0.2, so 0.8 m in front of the camera.
        let primitives = [Primitive {
            pose: Pose::from_translation(Vec3::new(0.0, 0.0, 0.1)),
            shape: PrimitiveShape::Box(Vec3::new(0.1, 0.1, 0.1)),
            label: 3,
            color: [1.0; 3],
        }];
        let frame = render(&camera, &primitives, 3.0);
        let centre = 24 * 64 + 32;
        assert!(
            (frame.depth[centre] - 0.8).abs() < 1e-4,
            "{}",
            frame.depth[centre]
        );
        assert_eq!(frame.label[centre], 3);
        assert_eq!(frame.label[0], BACKGROUND);
        assert_eq!(frame.depth[0], 0.0);
        // The box spans +-0.1 m at 0.8 m: 2 * 0.1 / 0.8 * 60 = 15 pixels wide.
        let row: Vec<u8> = (0..64).map(|u| frame.label[24 * 64 + u]).collect();
        let width = row.iter().filter(|&&l| l == 3).count();
        assert!((14..=16).contains(&width), "{width}");
        // Every back-projected box pixel lies on the top face.
        for v in 0..48 {
            for u in 0..64 {
                let i = v * 64 + u;
                if frame.label[i] == 3 {
                    let p = camera.back_project(u, v, frame.depth[i]);
                    assert!(
                        (p.z - 0.2).abs() < 1e-4
                            && p.x.abs() <= 0.1 + 1e-4
                            && p.y.abs() <= 0.1 + 1e-4,
                        "{p:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn cached_static_layer_renders_the_same_frame() {
        let config = CameraConfig::default();
        let camera = Pinhole::depth(&config);
        let primitives = [
            Primitive {
                pose: Pose::from_translation(Vec3::new(0.55, 0.0, -0.02)),
                shape: PrimitiveShape::Box(Vec3::new(0.6, 0.6, 0.02)),
                label: BACKGROUND,
                color: [0.5; 3],
            },
            Primitive {
                pose: Pose::from_parts(Vec3::new(0.5, 0.1, 0.05), Rot3::from_rotation_z(0.4)),
                shape: PrimitiveShape::Box(Vec3::new(0.03, 0.02, 0.05)),
                label: 1,
                color: [1.0; 3],
            },
            Primitive {
                pose: Pose::from_translation(Vec3::new(0.6, -0.1, 0.03)),
                shape: PrimitiveShape::Sphere(0.03),
                label: 2,
                color: [1.0; 3],
            },
        ];
        let direct = render(&camera, &primitives, 3.0);
        let mut cached = CachedRenderer::new(camera);
        for _ in 0..2 {
            let frame = cached.render(&primitives, 1, 3.0);
            assert_eq!(frame.label, direct.label);
            assert_eq!(frame.hit, direct.hit);
            for (a, b) in frame.depth.iter().zip(&direct.depth) {
                assert!((a - b).abs() < 1e-5);
            }
        }
        assert!(direct.label.contains(&1) && direct.label.contains(&2));
    }

    #[test]
    fn cylinder_and_sphere_intersections() {
        let cylinder = Primitive {
            pose: Pose::from_translation(Vec3::new(0.0, 0.0, 0.0)),
            shape: PrimitiveShape::Cylinder(0.5, 0.25),
            label: 0,
            color: [1.0; 3],
        };
        let (t, n) = cylinder
            .intersect(Vec3::new(-2.0, 0.0, 0.0), Vec3::X)
            .unwrap();
        assert!((t - 1.75).abs() < 1e-5 && (n - Vec3::NEG_X).length() < 1e-5);
        let (t, n) = cylinder
            .intersect(Vec3::new(0.0, 2.0, 0.0), Vec3::NEG_Y)
            .unwrap();
        assert!((t - 1.5).abs() < 1e-5 && (n - Vec3::Y).length() < 1e-5);
        let sphere = Primitive {
            shape: PrimitiveShape::Sphere(0.5),
            ..cylinder
        };
        let (t, _) = sphere
            .intersect(Vec3::new(0.0, 0.0, 3.0), Vec3::NEG_Z)
            .unwrap();
        assert!((t - 2.5).abs() < 1e-5);
        assert!(
            sphere
                .intersect(Vec3::new(0.0, 1.0, 3.0), Vec3::NEG_Z)
                .is_none()
        );
    }

    #[test]
    fn stratified_sampling_keeps_small_entities() {
        let config = looking_down();
        let camera = Pinhole::depth(&config);
        let primitives = [
            Primitive {
                pose: Pose::from_translation(Vec3::new(0.0, 0.0, -0.05)),
                shape: PrimitiveShape::Box(Vec3::new(1.0, 1.0, 0.05)),
                label: BACKGROUND,
                color: [1.0; 3],
            },
            Primitive {
                pose: Pose::from_translation(Vec3::new(0.0, 0.0, 0.02)),
                shape: PrimitiveShape::Sphere(0.02),
                label: 1,
                color: [1.0; 3],
            },
        ];
        let frame = render(&camera, &primitives, 3.0);
        let small = frame.label.iter().filter(|&&l| l == 1).count();
        assert!(small > 0 && small < 40, "{small}");
        let sampling = SamplingConfig {
            points_per_frame: 200,
            entity_quota: 50,
            workspace_min: [-1.0, -1.0, -0.2],
            workspace_max: [1.0, 1.0, 1.0],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (points, labels) = sample_point_cloud(&frame, &camera, &sampling, &mut rng);
        assert_eq!(points.len(), 200);
        assert_eq!(
            labels.iter().filter(|&&l| l == 1).count(),
            small,
            "all points of the small entity kept"
        );
    }

    #[test]
    fn noise_is_seeded() {
        let config = looking_down();
        let camera = Pinhole::depth(&config);
        let primitives = [Primitive {
            pose: Pose::from_translation(Vec3::new(0.0, 0.0, 0.1)),
            shape: PrimitiveShape::Box(Vec3::new(0.1, 0.1, 0.1)),
            label: 0,
            color: [1.0; 3],
        }];
        let noisy = |seed| {
            let mut frame = render(&camera, &primitives, 3.0);
            add_noise(
                &mut frame,
                &NoiseConfig::default(),
                1,
                &mut ChaCha8Rng::seed_from_u64(seed),
            );
            frame.depth
        };
        assert_eq!(noisy(5), noisy(5));
        assert_ne!(noisy(5), noisy(6));
    }
}
