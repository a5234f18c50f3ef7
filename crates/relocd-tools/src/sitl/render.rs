//! A deterministic ray-caster for the synthetic stereo sequence: an indoor room with
//! photograph-textured wall panels, a gravel floor, a brick ceiling and a few boxes and pillars,
//! seen by a stereo rig with EuRoC's cam0/cam1 geometry (pinhole, no distortion).
//!
//! Textures are filtered from mip pyramids (no texture aliasing at distance);
//! shading is Lambertian from one point light, the same for both cameras, so stereo matching
//! sees consistent images. Noise is a counter-based hash of (seed, frame, camera, pixel), so a
//! seed gives byte-identical images however many threads render.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use nalgebra::{Isometry3, Matrix4, Point3, Vector3};
use opencv::core::{Mat, Vector};
use opencv::imgcodecs;
use opencv::prelude::*;
use rayon::prelude::*;

use super::flight;
use crate::dataset::{AslWriter, CameraInfo, DatasetError};
use relocd_core::mission::Mission;
use relocd_core::trajectory::{StampedPose, TrajectoryError};
use relocd_core::util::rng::SimRng;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error(
        "texture {file} is missing or unreadable: run ./setup.sh, which extracts the scikit-image sample photographs into build/textures"
    )]
    Texture { file: PathBuf },
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Trajectory(#[from] TrajectoryError),
    #[error("cannot encode {file}: {message}")]
    Encode { file: PathBuf, message: String },
    #[error("mission {0} replays a recorded dataset: there is no scene to render")]
    NotRendered(String),
}

/// Where `setup.sh` puts the texture photographs (from the scikit-image wheel), or where the
/// package installs them.
pub fn default_texture_dir() -> PathBuf {
    relocd_core::install::layout().textures_dir.0.clone()
}

/// Wall pictures: CC0 or public-domain photographs shipped in scikit-image's wheel (see
/// `skimage/data/_fetchers.py` there for each one's source and licence).
const WALL_PICTURES: &[&str] = &[
    "astronaut.png",
    "camera.png",
    "chelsea.png",
    "coffee.png",
    "coins.png",
    "rocket.jpg",
    "hubble_deep_field.jpg",
    "retina.jpg",
    "ihc.png",
    "clock_motion.png",
    "cell.png",
    "text.png",
    "microaneurysms.png",
    "horse.png",
];
const FLOOR: &str = "gravel.png";
const CEILING: &str = "brick.png";
const BOX_SURFACE: &str = "grass.png";

/// EuRoC MAV cam0 and cam1 (Burri et al., IJRR 2016; V1_01 `sensor.yaml`): intrinsics and
/// body←camera extrinsics, with the distortion removed (the renderer is an ideal pinhole).
pub fn euroc_cameras(rate_hz: f64) -> [CameraInfo; 2] {
    let t_bs = |m: [f64; 16]| {
        let h = Matrix4::from_row_slice(&m);
        let r = nalgebra::Rotation3::from_matrix(&h.fixed_view::<3, 3>(0, 0).into_owned());
        Isometry3::from_parts(
            nalgebra::Translation3::new(h[(0, 3)], h[(1, 3)], h[(2, 3)]),
            nalgebra::UnitQuaternion::from_rotation_matrix(&r),
        )
    };
    [
        CameraInfo {
            width: 752,
            height: 480,
            intrinsics: [458.654, 457.296, 367.215, 248.375],
            distortion: [0.0; 4],
            t_bs: t_bs([
                0.0148655429818,
                -0.999880929698,
                0.00414029679422,
                -0.0216401454975,
                0.999557249008,
                0.0149672133247,
                0.025715529948,
                -0.064676986768,
                -0.0257744366974,
                0.00375618835797,
                0.999660727178,
                0.00981073058949,
                0.0,
                0.0,
                0.0,
                1.0,
            ]),
            rate_hz,
        },
        CameraInfo {
            width: 752,
            height: 480,
            intrinsics: [457.587, 456.134, 379.999, 255.238],
            distortion: [0.0; 4],
            t_bs: t_bs([
                0.0125552670891,
                -0.999755099723,
                0.0182237714554,
                -0.0198435579556,
                0.999598781151,
                0.0130119051815,
                0.0251588363115,
                0.0453689425024,
                -0.0253898008918,
                0.0179005838253,
                0.999517347078,
                0.00786212447038,
                0.0,
                0.0,
                0.0,
                1.0,
            ]),
            rate_hz,
        },
    ]
}

/// A counter-based hash: the same input always gives the same well-mixed 64 bits, so noise
/// does not depend on the order pixels are rendered in.
fn mix(z: u64) -> u64 {
    SimRng::new(z).next_u64()
}

fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// `x.floor()` for |x| < 2^63, inlined: on x86-64's baseline (no SSE4.1 `roundsd`)
/// `f64::floor` is a libm call, and the renderer floors several times per pixel.
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// The fractional part in [0, 1) (what `rem_euclid(1.0)` gives, without its `fmod` call).
fn fract(x: f64) -> f64 {
    x - floor(x)
}

fn range(rng: &mut SimRng, a: f64, b: f64) -> f64 {
    a + (b - a) * rng.uniform()
}

/// One mip level, 8-bit: a quarter of the memory of f32 keeps the textures in cache.
struct Level {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

/// A grey texture with its mip pyramid (2×2 box filter per level).
struct Texture {
    levels: Vec<Level>,
}

impl Texture {
    fn load(path: &Path) -> Result<Texture, RenderError> {
        let missing = || RenderError::Texture {
            file: path.to_path_buf(),
        };
        let img = imgcodecs::imread(path, imgcodecs::IMREAD_GRAYSCALE).map_err(|_| missing())?;
        if img.empty() || img.cols() < 8 || img.rows() < 8 {
            return Err(missing());
        }
        let (w, h) = (img.cols() as usize, img.rows() as usize);
        let mut px = Vec::with_capacity(w * h);
        for r in 0..h {
            let row = img.at_row::<u8>(r as i32).map_err(|_| missing())?;
            px.extend_from_slice(row);
        }
        let mut levels = vec![Level { w, h, px }];
        while let Some(l) = levels.last().filter(|l| l.w >= 2 && l.h >= 2) {
            let (nw, nh) = (l.w / 2, l.h / 2);
            let mut px = Vec::with_capacity(nw * nh);
            for y in 0..nh {
                for x in 0..nw {
                    let at =
                        |dx: usize, dy: usize| u32::from(l.px[(2 * y + dy) * l.w + 2 * x + dx]);
                    px.push(((at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1) + 2) / 4) as u8);
                }
            }
            levels.push(Level { w: nw, h: nh, px });
        }
        Ok(Texture { levels })
    }

    fn width(&self) -> usize {
        self.levels[0].w
    }

    /// Bilinear sample at `u`, `v` in [0, 1] (texture units; the texture wraps at its edges).
    fn bilinear(l: &Level, u: f64, v: f64) -> f32 {
        // Texel centres sit at half-integers, so x lies in [-0.5, w - 0.5]: x + 1 is positive
        // and truncation floors it.
        let x = u * l.w as f64 - 0.5;
        let y = v * l.h as f64 - 0.5;
        let (xa, ya) = ((x + 1.0) as isize - 1, (y + 1.0) as isize - 1);
        let (fx, fy) = ((x - xa as f64) as f32, (y - ya as f64) as f32);
        // xa lies in [-1, w - 1]: wrapping needs no modulo.
        let xa = if xa < 0 {
            l.w - 1
        } else {
            (xa as usize).min(l.w - 1)
        };
        let ya = if ya < 0 {
            l.h - 1
        } else {
            (ya as usize).min(l.h - 1)
        };
        let xb = if xa + 1 >= l.w { 0 } else { xa + 1 };
        let yb = if ya + 1 >= l.h { 0 } else { ya + 1 };
        let (ra, rb) = (
            &l.px[ya * l.w..(ya + 1) * l.w],
            &l.px[yb * l.w..(yb + 1) * l.w],
        );
        let f = |v: u8| f32::from(v);
        let top = f(ra[xa]) + (f(ra[xb]) - f(ra[xa])) * fx;
        let bottom = f(rb[xa]) + (f(rb[xb]) - f(rb[xa])) * fx;
        (top + (bottom - top) * fy) * (1.0 / 255.0)
    }

    /// Bilinear sample at `u`, `v` in [0, 1] from the mip level nearest to a footprint of
    /// `texels` level-0 texels per pixel: the mip chain removes the aliasing of distant texture at half the cost of
    /// trilinear filtering.
    fn sample(&self, u: f64, v: f64, texels: f64) -> f32 {
        // round(log2(texels)) is the binary exponent of texels·√2.
        let scaled = (texels * std::f64::consts::SQRT_2).max(1.0);
        let level = (((scaled.to_bits() >> 52) & 0x7ff) as usize).saturating_sub(1023);
        Self::bilinear(&self.levels[level.min(self.levels.len() - 1)], u, v)
    }
}

/// How a texture covers a surface.
#[derive(Clone, Copy)]
struct Material {
    texture: usize,
    /// Texture repeats per metre (the inverse of the span of one repeat).
    repeats_per_m: f64,
    /// Crop of the texture shown (origin and size in texture units), for panels.
    crop_origin: (f64, f64),
    crop_size: f64,
    mirror: bool,
    gain: f32,
}

/// A framed picture on a wall.
struct Panel {
    material: Material,
}

/// An axis-aligned box standing in the room.
struct Obstacle {
    min: Vector3<f64>,
    max: Vector3<f64>,
    material: Material,
}

/// Wall paint around the panels, and the dark frame of each panel (albedo).
const WALL_PAINT: f32 = 0.45;
const FRAME: f32 = 0.08;
/// Margin of paint around a panel and the frame width, metres.
const PANEL_MARGIN_M: f64 = 0.10;
const FRAME_M: f64 = 0.04;
/// Target panel width, metres; each wall is split into equal cells near this width.
const PANEL_CELL_M: f64 = 1.3;

/// How a wall of length `len` is split into two rows of framed panels.
struct WallLayout {
    cells: usize,
    cell_w: f64,
    inv_cell_w: f64,
    cell_h: f64,
    inv_cell_h: f64,
    inv_len: f64,
    /// Outer size of a panel's frame.
    inner_w: f64,
    inner_h: f64,
    /// Metres the picture spans (the frame's larger inner side).
    picture_span_m: f64,
}

impl WallLayout {
    fn new(len: f64, height: f64) -> WallLayout {
        let cells = ((len / PANEL_CELL_M).round() as usize).max(1);
        let cell_w = len / cells as f64;
        let cell_h = height / 2.0;
        let inner_w = cell_w - 2.0 * PANEL_MARGIN_M;
        let inner_h = cell_h - 2.0 * PANEL_MARGIN_M;
        WallLayout {
            cells,
            cell_w,
            inv_cell_w: 1.0 / cell_w,
            cell_h,
            inv_cell_h: 1.0 / cell_h,
            inv_len: 1.0 / len,
            inner_w,
            inner_h,
            picture_span_m: (inner_w - 2.0 * FRAME_M).max(inner_h - 2.0 * FRAME_M),
        }
    }
}

/// The room: walls x=0, x=X, y=0, y=Y (in that order), floor, ceiling, obstacles, light.
pub struct Scene {
    size: Vector3<f64>,
    textures: Vec<Texture>,
    /// Per wall: cells along the wall × 2 rows.
    walls: [Vec<Panel>; 4],
    layouts: [WallLayout; 4],
    floor: Material,
    ceiling: Material,
    obstacles: Vec<Obstacle>,
    light: Point3<f64>,
}

impl Scene {
    /// Builds the room of a mission from its seed; obstacles keep at least 0.6 m from every
    /// point in `keep_clear` (the flight path) and in the scene's `keep_clear_m`, so the camera
    /// never flies into one.
    pub fn build(
        mission: &Mission,
        texture_dir: &Path,
        keep_clear: &[Vector3<f64>],
    ) -> Result<Scene, RenderError> {
        let mut textures = Vec::new();
        let mut load = |name: &str| -> Result<usize, RenderError> {
            textures.push(Texture::load(&texture_dir.join(name))?);
            Ok(textures.len() - 1)
        };
        let pictures: Vec<usize> = WALL_PICTURES
            .iter()
            .map(|n| load(n))
            .collect::<Result<_, _>>()?;
        let floor_t = load(FLOOR)?;
        let ceiling_t = load(CEILING)?;
        let box_t = load(BOX_SURFACE)?;
        let Some(spec) = &mission.scene else {
            return Err(RenderError::NotRendered(mission.name.clone()));
        };
        let size = Vector3::from(spec.room_size_m);
        let keep_clear: Vec<Vector3<f64>> = keep_clear
            .iter()
            .copied()
            .chain(spec.keep_clear_m.iter().map(|p| Vector3::from(*p)))
            .collect();
        let mut rng = SimRng::new(mix(spec.seed));
        let plain = |texture, span_m: f64| Material {
            texture,
            repeats_per_m: 1.0 / span_m,
            crop_origin: (0.0, 0.0),
            crop_size: 1.0,
            mirror: false,
            gain: 1.0,
        };

        // Deal the pictures out so that neighbours differ; every panel also shows its own crop,
        // mirror and brightness, so repeated photographs still look like different places.
        let lengths = [size.y, size.y, size.x, size.x];
        let mut deck: Vec<usize> = Vec::new();
        let mut walls: [Vec<Panel>; 4] = Default::default();
        let layouts = lengths.map(|len| WallLayout::new(len, size.z));
        for (w, layout) in layouts.iter().enumerate() {
            let cells = layout.cells;
            for _ in 0..cells * 2 {
                if deck.is_empty() {
                    deck = pictures.clone();
                    for i in (1..deck.len()).rev() {
                        deck.swap(i, rng.below(i + 1));
                    }
                }
                let texture = deck.pop().unwrap_or(pictures[0]);
                let crop_size = range(&mut rng, 0.55, 1.0);
                walls[w].push(Panel {
                    material: Material {
                        texture,
                        // The picture fills the frame: its span is the frame's larger side.
                        repeats_per_m: 1.0 / layout.picture_span_m,
                        crop_origin: (
                            range(&mut rng, 0.0, 1.0 - crop_size),
                            range(&mut rng, 0.0, 1.0 - crop_size),
                        ),
                        crop_size,
                        mirror: rng.uniform() < 0.5,
                        gain: range(&mut rng, 0.75, 1.2) as f32,
                    },
                });
            }
        }

        let mut obstacles: Vec<Obstacle> = Vec::new();
        let wanted = [(spec.boxes, false), (spec.pillars, true)];
        for (count, pillar) in wanted {
            let mut placed = 0;
            let mut tries = 0;
            while placed < count && tries < 2000 {
                tries += 1;
                let half = if pillar {
                    0.18
                } else {
                    range(&mut rng, 0.2, 0.45)
                };
                let height = if pillar {
                    size.z
                } else {
                    range(&mut rng, 0.4, 1.2)
                };
                let cx = range(&mut rng, 0.8 + half, size.x - 0.8 - half);
                let cy = range(&mut rng, 0.8 + half, size.y - 0.8 - half);
                let min = Vector3::new(cx - half, cy - half, 0.0);
                let max = Vector3::new(cx + half, cy + half, height);
                let clear = keep_clear.iter().all(|p| {
                    let d = Vector3::new(
                        (min.x - p.x).max(p.x - max.x).max(0.0),
                        (min.y - p.y).max(p.y - max.y).max(0.0),
                        (min.z - p.z).max(p.z - max.z).max(0.0),
                    );
                    d.norm() > 0.6
                });
                let apart = obstacles.iter().all(|o| {
                    min.x > o.max.x + 0.3
                        || max.x < o.min.x - 0.3
                        || min.y > o.max.y + 0.3
                        || max.y < o.min.y - 0.3
                });
                if clear && apart {
                    let mut material = plain(
                        if pillar {
                            pictures[rng.below(pictures.len())]
                        } else {
                            box_t
                        },
                        0.7,
                    );
                    material.gain = range(&mut rng, 0.7, 1.1) as f32;
                    obstacles.push(Obstacle { min, max, material });
                    placed += 1;
                }
            }
        }
        Ok(Scene {
            size,
            textures,
            walls,
            layouts,
            floor: plain(floor_t, 1.1),
            ceiling: plain(ceiling_t, 1.6),
            obstacles,
            light: Point3::new(size.x * 0.5, size.y * 0.45, size.z - 0.2),
        })
    }

    /// Albedo of a material at surface coordinates (metres) with a pixel footprint (metres).
    fn albedo(&self, m: &Material, s: f64, t: f64, footprint_m: f64) -> f32 {
        let tex = &self.textures[m.texture];
        let texels_per_m = tex.width() as f64 * m.crop_size * m.repeats_per_m;
        let (mut u, v) = (s * m.repeats_per_m, t * m.repeats_per_m);
        if m.mirror {
            u = -u;
        }
        let u = m.crop_origin.0 + fract(u) * m.crop_size;
        let v = m.crop_origin.1 + fract(v) * m.crop_size;
        tex.sample(u, v, footprint_m * texels_per_m) * m.gain
    }

    /// Albedo on wall `w` at distance `s` along it and height `h`.
    fn wall_albedo(&self, w: usize, s: f64, h: f64, footprint_m: f64) -> f32 {
        let l = &self.layouts[w];
        let (cx, cy) = (
            ((s * l.inv_cell_w) as usize).min(l.cells - 1),
            ((h * l.inv_cell_h) as usize).min(1),
        );
        // Position in the panel's frame (the frame's outer corner is the origin).
        let ps = s - cx as f64 * l.cell_w - PANEL_MARGIN_M;
        let ph = h - cy as f64 * l.cell_h - PANEL_MARGIN_M;
        let picture_at = || {
            let m = &self.walls[w][cy * l.cells + cx].material;
            self.albedo(m, ps - FRAME_M, l.inner_h - FRAME_M - ph, footprint_m)
        };
        let half = 0.5 * footprint_m;
        // Most pixels of a panel see only the picture.
        if ps - half > FRAME_M
            && ph - half > FRAME_M
            && ps + half < l.inner_w - FRAME_M
            && ph + half < l.inner_h - FRAME_M
        {
            return picture_at();
        }
        // Paint with a faint gradient along the wall so bare wall is not perfectly flat.
        let paint = WALL_PAINT * (0.9 + 0.2 * (s * l.inv_len) as f32);
        // The frame's edges are box-filtered over the pixel footprint (the fraction of the
        // footprint each region covers): a hard edge would sit on whole pixels, and stereo
        // matching and corner detection would lock onto it.
        let per_m = 1.0 / footprint_m;
        let cover = |x: f64, lo: f64, hi: f64| {
            (((x + half).min(hi) - (x - half).max(lo)) * per_m).clamp(0.0, 1.0) as f32
        };
        let panel = cover(ps, 0.0, l.inner_w) * cover(ph, 0.0, l.inner_h);
        if panel == 0.0 {
            return paint;
        }
        let picture =
            cover(ps, FRAME_M, l.inner_w - FRAME_M) * cover(ph, FRAME_M, l.inner_h - FRAME_M);
        let mut albedo = paint * (1.0 - panel) + FRAME * (panel - picture);
        if picture > 0.0 {
            albedo += picture * picture_at();
        }
        albedo
    }

    /// Where a ray from `o` along `d` (any length) first meets the room: the ray parameter `t`
    /// (the point is `o + t·d`), the axis of the surface's normal and the obstacle hit, if any.
    /// Only the obstacles whose screen rectangle contains pixel (`px`, `py`) are tested.
    #[inline(always)]
    fn intersect(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        screen: &[ScreenRect],
        (px, py): (f64, f64),
    ) -> Option<RayHit> {
        // Room interior: the nearest wall the ray leaves through.
        let inv = Vector3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        let mut best_t = f64::INFINITY;
        let mut best_axis = 0;
        for i in 0..3 {
            let t = if d[i] > 1e-12 {
                (self.size[i] - o[i]) * inv[i]
            } else if d[i] < -1e-12 {
                -o[i] * inv[i]
            } else {
                f64::INFINITY
            };
            if t < best_t {
                best_t = t;
                best_axis = i;
            }
        }
        let mut obstacle = None;
        for rect in screen {
            if px < rect.x0 || px > rect.x1 || py < rect.y0 || py > rect.y1 {
                continue;
            }
            // A ray enters a convex box through at most one of the faces towards the camera.
            for f in &rect.faces[..rect.face_count] {
                let t = (f.at - o[f.axis]) * inv[f.axis];
                // Also false for the NaN of a ray parallel to the face.
                if !(t > 1e-6 && t < best_t) {
                    continue;
                }
                let (pj, pk) = (o[f.j] + d[f.j] * t, o[f.k] + d[f.k] * t);
                if pj >= f.lo.0 && pj <= f.hi.0 && pk >= f.lo.1 && pk <= f.hi.1 {
                    best_t = t;
                    best_axis = f.axis;
                    obstacle = Some(rect.obstacle);
                    break;
                }
            }
        }
        best_t.is_finite().then_some(RayHit {
            t: best_t,
            axis: best_axis,
            obstacle,
        })
    }

    /// Traces one ray from `o` along `d` (any length); returns radiance in [0, ~1.3] before
    /// exposure.
    fn trace(
        &self,
        o: &Point3<f64>,
        d: &Vector3<f64>,
        pixel_angle: f64,
        screen: &[ScreenRect],
        pixel: (f64, f64),
    ) -> f32 {
        let Some(RayHit {
            t: best_t,
            axis: best_axis,
            obstacle: hit_obstacle,
        }) = self.intersect(o, d, screen, pixel)
        else {
            return 0.0;
        };
        let p = o + d * best_t;
        let mut n = Vector3::zeros();
        n[best_axis] = -d[best_axis].signum();
        // `d` is not normalised: `best_t · |d|` is the distance, `|d_axis| / |d|` the cosine.
        let len = d.norm();
        let cos = (d[best_axis].abs() / len).max(0.05);
        let footprint = best_t * len * pixel_angle / cos;
        let albedo = match hit_obstacle {
            Some(k) => {
                let m = &self.obstacles[k].material;
                let (s, t) = match best_axis {
                    0 => (p.y, p.z),
                    1 => (p.x, p.z),
                    _ => (p.x, p.y),
                };
                self.albedo(m, s + k as f64 * 0.37, t, footprint)
            }
            None => match (best_axis, d[best_axis] > 0.0) {
                (0, false) => self.wall_albedo(0, p.y, p.z, footprint),
                (0, true) => self.wall_albedo(1, self.size.y - p.y, p.z, footprint),
                (1, false) => self.wall_albedo(2, self.size.x - p.x, p.z, footprint),
                (1, true) => self.wall_albedo(3, p.x, p.z, footprint),
                (_, false) => self.albedo(&self.floor, p.x, p.y, footprint),
                (_, true) => self.albedo(&self.ceiling, p.x, p.y, footprint),
            },
        };
        let l = self.light - p;
        let dist2 = l.norm_squared();
        let diffuse = n.dot(&l).max(0.0) / (dist2.sqrt() * (1.0 + 0.03 * dist2));
        albedo * (0.35 + 0.9 * diffuse as f32)
    }

    /// Image rectangles that contain each obstacle (whole image when a corner is behind the
    /// camera), one pixel of margin.
    fn screen_rects(&self, world_from_cam: &Isometry3<f64>, cam: &CameraInfo) -> Vec<ScreenRect> {
        let [fu, fv, cu, cv] = cam.intrinsics;
        let cam_from_world = world_from_cam.inverse();
        let o = world_from_cam.translation.vector;
        self.obstacles
            .iter()
            .enumerate()
            .map(|(k, ob)| {
                let mut faces = [Face::default(); 3];
                let mut face_count = 0;
                for axis in 0..3 {
                    let at = if o[axis] < ob.min[axis] {
                        ob.min[axis]
                    } else if o[axis] > ob.max[axis] {
                        ob.max[axis]
                    } else {
                        continue;
                    };
                    let (j, k) = ((axis + 1) % 3, (axis + 2) % 3);
                    faces[face_count] = Face {
                        axis,
                        at,
                        j,
                        k,
                        lo: (ob.min[j], ob.min[k]),
                        hi: (ob.max[j], ob.max[k]),
                    };
                    face_count += 1;
                }
                let mut r = ScreenRect {
                    obstacle: k,
                    x0: f64::INFINITY,
                    x1: f64::NEG_INFINITY,
                    y0: f64::INFINITY,
                    y1: f64::NEG_INFINITY,
                    faces,
                    face_count,
                };
                for c in 0..8 {
                    let corner = Point3::new(
                        if c & 1 == 0 { ob.min.x } else { ob.max.x },
                        if c & 2 == 0 { ob.min.y } else { ob.max.y },
                        if c & 4 == 0 { ob.min.z } else { ob.max.z },
                    );
                    let p = cam_from_world * corner;
                    if p.z <= 1e-3 {
                        return ScreenRect {
                            x0: f64::NEG_INFINITY,
                            x1: f64::INFINITY,
                            y0: f64::NEG_INFINITY,
                            y1: f64::INFINITY,
                            ..r
                        };
                    }
                    let (u, v) = (fu * p.x / p.z + cu, fv * p.y / p.z + cv);
                    r.x0 = r.x0.min(u - 1.0);
                    r.x1 = r.x1.max(u + 1.0);
                    r.y0 = r.y0.min(v - 1.0);
                    r.y1 = r.y1.max(v + 1.0);
                }
                r
            })
            .filter(|r| {
                r.x1 >= 0.0
                    && r.y1 >= 0.0
                    && r.x0 <= f64::from(cam.width)
                    && r.y0 <= f64::from(cam.height)
            })
            .collect()
    }

    /// Renders one mono8 image of camera `cam` for a rig at `world_from_body`.
    pub fn render(
        &self,
        cam: &CameraInfo,
        body_pose: &Isometry3<f64>,
        noise: &NoiseSpec,
        frame: u64,
        cam_index: u64,
    ) -> Vec<u8> {
        let world_from_cam = body_pose * cam.t_bs;
        let [fu, fv, cu, cv] = cam.intrinsics;
        let o = Point3::from(world_from_cam.translation.vector);
        let r = world_from_cam.rotation.to_rotation_matrix();
        let (w, h) = (cam.width as usize, cam.height as usize);
        let pixel_angle = 1.0 / fu;
        let frame_key = mix(noise.seed ^ mix(frame.wrapping_mul(2).wrapping_add(cam_index)));
        let exposure =
            1.0 + noise.exposure_jitter * (2.0 * unit(mix(noise.seed ^ mix(frame))) - 1.0);
        let screen = self.screen_rects(&world_from_cam, cam);
        let mut out = vec![0u8; w * h];
        // Ray directions step linearly across the image: d(x, y) = d00 + x·dx + y·dy.
        let dx = r * Vector3::new(1.0 / fu, 0.0, 0.0);
        let dy = r * Vector3::new(0.0, 1.0 / fv, 0.0);
        let d00 = r * Vector3::new(-cu / fu, -cv / fv, 1.0);
        let noise_scale = 6f64.sqrt() * noise.std_dn;
        for (y, row) in out.chunks_mut(w).enumerate() {
            // OpenCV's convention: pixel (0, 0) is centred on image coordinates (0, 0).
            let d_row = d00 + dy * y as f64;
            for (x, px) in row.iter_mut().enumerate() {
                let d = d_row + dx * x as f64;
                let radiance =
                    f64::from(self.trace(&o, &d, pixel_angle, &screen, (x as f64, y as f64)))
                        * exposure;
                let hsh = mix(frame_key ^ ((y * w + x) as u64));
                // Sum of two uniforms (the hash's two 32-bit halves): a triangular
                // approximation of Gaussian noise.
                let (u1, u2) = ((hsh >> 32) as f64, (hsh & 0xFFFF_FFFF) as f64);
                let n = ((u1 + u2) / 4_294_967_296.0 - 1.0) * noise_scale;
                // Round half up: the value is clamped to [0, 255] first, so truncation floors.
                *px = (radiance * 255.0 + n + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    /// The scene points camera `cam` sees from a rig at `body_pose`, one per cell of a grid of
    /// `step_px` pixels: what [`Scene::visible_share`] checks another view against.
    pub fn view_points(
        &self,
        cam: &CameraInfo,
        body_pose: &Isometry3<f64>,
        step_px: u32,
    ) -> Vec<Point3<f64>> {
        let world_from_cam = body_pose * cam.t_bs;
        let [fu, fv, cu, cv] = cam.intrinsics;
        let o = Point3::from(world_from_cam.translation.vector);
        let screen = self.screen_rects(&world_from_cam, cam);
        let step = step_px.max(1) as usize;
        let mut out = Vec::new();
        for y in (step / 2..cam.height as usize).step_by(step) {
            for x in (step / 2..cam.width as usize).step_by(step) {
                let (xf, yf) = (x as f64, y as f64);
                let d = world_from_cam.rotation * Vector3::new((xf - cu) / fu, (yf - cv) / fv, 1.0);
                if let Some(hit) = self.intersect(&o, &d, &screen, (xf, yf)) {
                    out.push(o + d * hit.t);
                }
            }
        }
        out
    }

    /// The share of `points` (scene points, see [`Scene::view_points`]) that camera `cam` sees
    /// from a rig at `body_pose`: in front of it, inside its image, and with nothing nearer on
    /// the ray. This is the view overlap that decides whether two keyframes show one place,
    /// whatever the angle between them.
    pub fn visible_share(
        &self,
        cam: &CameraInfo,
        body_pose: &Isometry3<f64>,
        points: &[Point3<f64>],
    ) -> f64 {
        if points.is_empty() {
            return 0.0;
        }
        let world_from_cam = body_pose * cam.t_bs;
        let cam_from_world = world_from_cam.inverse();
        let [fu, fv, cu, cv] = cam.intrinsics;
        let o = Point3::from(world_from_cam.translation.vector);
        let screen = self.screen_rects(&world_from_cam, cam);
        let (w, h) = (f64::from(cam.width), f64::from(cam.height));
        let seen = points
            .iter()
            .filter(|p| {
                let c = cam_from_world * **p;
                if c.z <= 0.05 {
                    return false;
                }
                let (u, v) = (fu * c.x / c.z + cu, fv * c.y / c.z + cv);
                if !(u >= 0.0 && u < w && v >= 0.0 && v < h) {
                    return false;
                }
                // Along `d = p - o` the point sits at t = 1; a hit clearly before it hides it.
                let d = **p - o;
                self.intersect(&o, &d, &screen, (u, v))
                    .is_some_and(|hit| hit.t > 1.0 - VISIBILITY_TOLERANCE)
            })
            .count();
        seen as f64 / points.len() as f64
    }
}

/// Where an obstacle can appear in an image, and its faces towards the camera.
struct ScreenRect {
    obstacle: usize,
    x0: f64,
    x1: f64,
    y0: f64,
    y1: f64,
    faces: [Face; 3],
    face_count: usize,
}

/// A box face towards the camera: the plane `axis` = `at`, bounded by `lo` and `hi` on the
/// two other axes `j` and `k`.
#[derive(Clone, Copy, Default)]
struct Face {
    axis: usize,
    at: f64,
    j: usize,
    k: usize,
    lo: (f64, f64),
    hi: (f64, f64),
}

/// Share of a ray's length by which a hit may fall short of a scene point and still count as
/// the point itself (the point lies on the surface the ray meets).
const VISIBILITY_TOLERANCE: f64 = 0.01;

/// Where a ray meets the scene (see [`Scene::intersect`]).
#[derive(Clone, Copy, Debug)]
struct RayHit {
    t: f64,
    axis: usize,
    obstacle: Option<usize>,
}

/// Sensor effects of the rendering.
#[derive(Clone, Copy, Debug)]
pub struct NoiseSpec {
    pub seed: u64,
    pub std_dn: f64,
    pub exposure_jitter: f64,
}

/// Writes a mono8 image as PNG.
pub fn write_png(path: &Path, w: u32, h: u32, px: &[u8]) -> Result<(), RenderError> {
    let enc = |message: String| RenderError::Encode {
        file: path.to_path_buf(),
        message,
    };
    let mat =
        Mat::new_rows_cols_with_data(h as i32, w as i32, px).map_err(|e| enc(e.to_string()))?;
    // Huffman-only deflate: noisy camera images gain little from LZ matching, and it is several
    // times faster than even level 1.
    let params = Vector::<i32>::from_slice(&[
        imgcodecs::IMWRITE_PNG_STRATEGY,
        imgcodecs::IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
    ]);
    let ok = imgcodecs::imwrite(path, &mat, &params).map_err(|e| enc(e.to_string()))?;
    if !ok {
        return Err(enc("imwrite returned false".to_string()));
    }
    Ok(())
}

/// What a sequence render produced.
#[derive(Debug, serde::Serialize)]
pub struct RenderSummary {
    pub frames: usize,
    pub seconds: f64,
    pub frames_per_second: f64,
    /// Process CPU time (user + system, all threads) per stereo frame, PNG writing and scene
    /// set-up included: unlike the wall time, it hardly changes when other work shares the
    /// cores. `None` where `/proc/self/stat` is unavailable.
    pub cpu_seconds_per_frame: Option<f64>,
}

/// Renders the mission's flight (its first `max_frames`, or all) into `out` in the EuRoC ASL
/// layout.
pub fn render_sequence(
    mission: &Mission,
    texture_dir: &Path,
    out: &Path,
    max_frames: Option<usize>,
) -> Result<RenderSummary, RenderError> {
    let started = std::time::Instant::now();
    let cpu_at_start = relocd_core::util::process::process_cpu_seconds();
    let all = flight::body_poses(mission)?;
    // Obstacles keep clear of the whole flight, so a partial render shows the same scene.
    let keep_clear: Vec<Vector3<f64>> = all
        .iter()
        .map(|p| p.world_from_body.translation.vector)
        .collect();
    let scene = Scene::build(mission, texture_dir, &keep_clear)?;
    let poses = &all[..max_frames.unwrap_or(all.len()).min(all.len())];
    let cams = euroc_cameras(mission.camera_rate_hz);
    let writer = AslWriter::create(out, &cams)?;
    let noise = NoiseSpec {
        seed: mission.render.seed,
        std_dn: mission.render.noise_std_dn,
        exposure_jitter: mission.render.exposure_jitter,
    };
    let done = AtomicUsize::new(0);
    let total = poses.len();
    poses
        .par_iter()
        .enumerate()
        .try_for_each(|(i, p): (usize, &StampedPose)| {
            for (c, cam) in cams.iter().enumerate() {
                let px = scene.render(cam, &p.world_from_body, &noise, i as u64, c as u64);
                write_png(&writer.image_path(c, p.t_ns), cam.width, cam.height, &px)?;
            }
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            if n.is_multiple_of((total / 10).max(1)) || n == total {
                tracing::info!(frames = n, of = total, "rendering");
            }
            Ok::<(), RenderError>(())
        })?;
    let stamps: Vec<i64> = poses.iter().map(|p| p.t_ns).collect();
    writer.write_index(0, &stamps)?;
    writer.write_index(1, &stamps)?;
    writer.write_groundtruth(poses)?;
    let seconds = started.elapsed().as_secs_f64();
    let cpu_seconds = relocd_core::util::process::process_cpu_seconds()
        .zip(cpu_at_start)
        .map(|(end, start)| end - start);
    Ok(RenderSummary {
        frames: total,
        seconds,
        frames_per_second: total as f64 / seconds,
        cpu_seconds_per_frame: cpu_seconds.map(|c| c / total.max(1) as f64),
    })
}
