//! The two relative-pose solvers: PnP RANSAC (Grunert's three-point pose, then a robust
//! refinement) from A's stereo points to B's pixels, and a closed-form 3-D–3-D rigid fit
//! (Kabsch/Horn via SVD) inside RANSAC. Both return `cam_b_from_cam_a` (points of A's camera frame
//! into B's) in rectified camera frames.

use nalgebra::{
    Isometry3, Matrix2, Matrix2x3, Matrix3, Matrix3x6, Matrix6, Point3, Rotation3, Translation3,
    UnitQuaternion, Vector2, Vector3, Vector6,
};

use super::RectifiedCamera;
use relocd_core::util::rng::SimRng;

/// A solved pose and the indices of the correspondences agreeing with it.
#[derive(Clone, Debug)]
pub struct Solved {
    pub cam_b_from_cam_a: Isometry3<f64>,
    pub inliers: Vec<usize>,
}

/// PnP's correspondences: A's stereo points and the pixels of B that match them.
#[derive(Clone, Copy, Debug)]
pub struct PnpPoints<'a> {
    /// Points in A's camera frame (m).
    pub at_m: &'a [Vector3<f64>],
    /// Standard deviation of each point's depth along A's ray (m); 0 where it is taken as exact.
    pub depth_sigma_m: &'a [f64],
    /// The matching pixels of B.
    pub pixels_b: &'a [[f64; 2]],
}

/// Pixel of a point in `cam`'s frame; `None` behind the camera.
pub(super) fn project(cam: &RectifiedCamera, p: &Vector3<f64>) -> Option<[f64; 2]> {
    (p.z > 1e-6).then(|| {
        [
            cam.f_px * p.x / p.z + cam.cx_px,
            cam.f_px * p.y / p.z + cam.cy_px,
        ]
    })
}

/// A point of A seen from B under `b_from_a`.
struct Projected {
    /// The point in B's camera frame (m).
    in_b: Vector3<f64>,
    /// Its pixel in B (px, as [`project`]).
    uv: Vector2<f64>,
    /// How far that pixel moves per `depth_sigma_m` of error in the point's depth along A's ray
    /// (px): a stereo point is exact across A's ray and uncertain along it, and a view from
    /// another angle sees that uncertainty sideways.
    slope: Vector2<f64>,
}

/// [`Projected`]; `None` behind B's camera.
fn project_with_depth_slope(
    cam_b: &RectifiedCamera,
    b_from_a: &Isometry3<f64>,
    point_a: &Vector3<f64>,
    depth_sigma_m: f64,
) -> Option<Projected> {
    let in_b = (b_from_a * Point3::from(*point_a)).coords;
    let [u, v] = project(cam_b, &in_b)?;
    let slope = if depth_sigma_m <= 0.0 || point_a.z <= 1e-6 {
        Vector2::zeros()
    } else {
        let along_ray = b_from_a.rotation * (point_a / point_a.z);
        pixel_jacobian(cam_b.f_px, &in_b) * along_ray * depth_sigma_m
    };
    Some(Projected {
        in_b,
        uv: Vector2::new(u, v),
        slope,
    })
}

/// d(pixel)/d(point) of the pinhole projection at `q` (camera frame, z > 0).
fn pixel_jacobian(f: f64, q: &Vector3<f64>) -> Matrix2x3<f64> {
    let iz = 1.0 / q.z;
    Matrix2x3::new(
        f * iz,
        0.0,
        -f * q.x * iz * iz,
        0.0,
        f * iz,
        -f * q.y * iz * iz,
    )
}

/// The norm (px) of a reprojection error `e` under the covariance I + s·sᵀ (px²): a keypoint
/// noise of 1 px plus the depth uncertainty's slope `s` (Sherman–Morrison for the inverse).
/// With `s` = 0 it is the plain pixel distance.
fn discounted_norm(e: &Vector2<f64>, s: &Vector2<f64>) -> f64 {
    let along = s.dot(e);
    (e.norm_squared() - along * along / (1.0 + s.norm_squared()))
        .max(0.0)
        .sqrt()
}

/// `(I + s·sᵀ)^(-1/2)`, which whitens an error of covariance I + s·sᵀ.
fn whitening(s: &Vector2<f64>) -> Matrix2<f64> {
    let s2 = s.norm_squared();
    if s2 <= 0.0 {
        return Matrix2::identity();
    }
    let u = s / s2.sqrt();
    Matrix2::identity() + (1.0 / (1.0 + s2).sqrt() - 1.0) * u * u.transpose()
}

/// Reprojection error (px) of a point of A in B's image under `b_from_a`, with the part that the
/// point's depth uncertainty explains discounted ([`discounted_norm`]).
fn pixel_error(
    cam_b: &RectifiedCamera,
    b_from_a: &Isometry3<f64>,
    point_a: &Vector3<f64>,
    depth_sigma_m: f64,
    pixel_b: [f64; 2],
) -> f64 {
    match project_with_depth_slope(cam_b, b_from_a, point_a, depth_sigma_m) {
        Some(p) => discounted_norm(&(p.uv - Vector2::new(pixel_b[0], pixel_b[1])), &p.slope),
        None => f64::INFINITY,
    }
}

/// The PnP refinement weighs reprojection errors with a Cauchy kernel whose scale follows the
/// pair's own noise. Keypoint positions of matched ORB features are heavy-tailed: on rendered
/// pairs with exact ground truth, correct matches reproject with a median error of 0.5 px but a
/// 90th percentile of 1.6 px. Least squares lets that tail pull the pose along its weakest
/// direction (sideways with a matching turn, when the view is mostly one wall) by 1-3 cm; the
/// kernel bounds each match's pull. Real EuRoC pairs have larger residuals (median about 1 px),
/// hence a scale measured per pair rather than a fixed one (the rendered pairs of
/// `tests/integration/synthetic.rs` with and without it: docs/deployment.md).
///
/// c = 2.385 σ is the Cauchy tuning with 95 % efficiency under Gaussian noise (Zhang, "Parameter
/// estimation techniques", 1997); σ is estimated from the median reprojection error, which is
/// σ·√(2 ln 2) for a 2-D Gaussian.
const CAUCHY_C_PER_SIGMA: f64 = 2.385;
const MEDIAN_PER_SIGMA: f64 = 1.177_410_022_515_474_7;
/// Median norm per σ of a 3-D Gaussian error (a stereo measurement u, v, disparity).
const STEREO_MEDIAN_PER_SIGMA: f64 = 1.538;
/// Floor of the kernel scale (px): exact correspondences (tests, noise-free renders) would
/// otherwise shrink it to zero.
const MIN_CAUCHY_SCALE_PX: f64 = 0.1;

/// The Cauchy scale (px) for errors whose median norm is `median_per_sigma` σ; reorders
/// `errors`.
fn cauchy_scale(errors: &mut [f64], median_per_sigma: f64) -> f64 {
    if errors.is_empty() {
        return MIN_CAUCHY_SCALE_PX;
    }
    let mid = errors.len() / 2;
    let median = *errors.select_nth_unstable_by(mid, f64::total_cmp).1;
    (CAUCHY_C_PER_SIGMA * median / median_per_sigma).max(MIN_CAUCHY_SCALE_PX)
}

/// Gauss–Newton iterations per refinement, and the step norm that counts as converged.
const REFINE_ITERATIONS: usize = 15;
const REFINE_CONVERGED: f64 = 1e-10;
/// Refine-and-recount rounds after RANSAC: the inlier set settles in two or three.
const REFINE_ROUNDS: usize = 3;

/// How the reprojection errors are weighted.
#[derive(Clone, Copy)]
enum Kernel {
    LeastSquares,
    /// Weight 1 / (1 + (r / c)²) for an error of r px, with the scale c (px).
    Cauchy(f64),
}

/// Gauss–Newton (iteratively reweighted) on the reprojection errors (px) of `points.at_m` in B's
/// image, whitened by each point's depth uncertainty, over the correspondences `idx`, from
/// `start`. The pose is perturbed on the left, `exp(δ)·T`, with the analytic Jacobian of the
/// pinhole projection (the whitening is held for each step).
fn refine_reprojection(
    points: &PnpPoints<'_>,
    cam_b: &RectifiedCamera,
    idx: &[usize],
    start: Isometry3<f64>,
    kernel: Kernel,
) -> Isometry3<f64> {
    let mut pose = start;
    for _ in 0..REFINE_ITERATIONS {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        for &i in idx {
            let Some(Projected { in_b: q, uv, slope }) =
                project_with_depth_slope(cam_b, &pose, &points.at_m[i], points.depth_sigma_m[i])
            else {
                continue;
            };
            let whiten = whitening(&slope);
            let r = whiten * (uv - Vector2::new(points.pixels_b[i][0], points.pixels_b[i][1]));
            let mut d_q_d_delta = Matrix3x6::<f64>::zeros();
            d_q_d_delta
                .fixed_view_mut::<3, 3>(0, 0)
                .copy_from(&Matrix3::identity());
            d_q_d_delta
                .fixed_view_mut::<3, 3>(0, 3)
                .copy_from(&(-q.cross_matrix()));
            let j = whiten * pixel_jacobian(cam_b.f_px, &q) * d_q_d_delta;
            let w = match kernel {
                Kernel::LeastSquares => 1.0,
                Kernel::Cauchy(c) => 1.0 / (1.0 + r.norm_squared() / (c * c)),
            };
            h += w * j.transpose() * j;
            g += w * j.transpose() * r;
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&(-g))) else {
            break;
        };
        if !step.iter().all(|x| x.is_finite()) {
            break;
        }
        pose = Isometry3::new(
            step.fixed_rows::<3>(0).into_owned(),
            step.fixed_rows::<3>(3).into_owned(),
        ) * pose;
        if step.norm() < REFINE_CONVERGED {
            break;
        }
    }
    pose
}

/// Points per PnP sample: three for the pose, one to choose among its solutions.
const PNP_SAMPLE: usize = 4;
/// RANSAC stops once a sample of inliers only has been drawn with this probability.
const RANSAC_CONFIDENCE: f64 = 0.999;

/// Samples needed to draw one of inliers only with [`RANSAC_CONFIDENCE`], for an inlier
/// fraction `w` and samples of `size`.
fn samples_needed(w: f64, size: usize) -> usize {
    let all_inliers = w.powi(size as i32);
    if all_inliers >= 1.0 {
        return 1;
    }
    if all_inliers <= 0.0 {
        return usize::MAX;
    }
    ((1.0 - RANSAC_CONFIDENCE).ln() / (1.0 - all_inliers).ln()).ceil() as usize
}

/// Real roots of `c[4]·x⁴ + c[3]·x³ + c[2]·x² + c[1]·x + c[0]`, from the eigenvalues of its
/// companion matrix, each polished by two Newton steps.
fn quartic_roots(c: [f64; 5]) -> Vec<f64> {
    let largest = c.iter().map(|x| x.abs()).fold(0.0, f64::max);
    // Also true for NaN coefficients.
    if c[4].abs().partial_cmp(&(1e-12 * largest)) != Some(std::cmp::Ordering::Greater) {
        return Vec::new();
    }
    // Ones below the diagonal, the negated monic coefficients in the last column.
    let m = nalgebra::Matrix4::from_fn(|row, col| {
        if col == 3 {
            -c[row] / c[4]
        } else if row == col + 1 {
            1.0
        } else {
            0.0
        }
    });
    let value = |x: f64| (((c[4] * x + c[3]) * x + c[2]) * x + c[1]) * x + c[0];
    let slope = |x: f64| ((4.0 * c[4] * x + 3.0 * c[3]) * x + 2.0 * c[2]) * x + c[1];
    m.complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= 1e-6 * (1.0 + z.re.abs()))
        .map(|z| {
            let mut x = z.re;
            for _ in 0..2 {
                let d = slope(x);
                if d.abs() > 1e-15 {
                    x -= value(x) / d;
                }
            }
            x
        })
        .filter(|x| x.is_finite())
        .collect()
}

/// Grunert's three-point pose (as reviewed by Haralick et al., IJCV 1994): the poses
/// `cam_from_world` that put `points[i]` on the unit bearing `bearings[i]`, up to four.
fn p3p_grunert(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> Vec<Isometry3<f64>> {
    let a2 = (points[1] - points[2]).norm_squared();
    let b2 = (points[0] - points[2]).norm_squared();
    let c2 = (points[0] - points[1]).norm_squared();
    if b2.is_nan() || b2 <= 1e-12 {
        return Vec::new();
    }
    let cos_a = bearings[1].dot(&bearings[2]);
    let cos_b = bearings[0].dot(&bearings[2]);
    let cos_g = bearings[0].dot(&bearings[1]);
    let (amc, apc, bmc, bma) = (
        (a2 - c2) / b2,
        (a2 + c2) / b2,
        (b2 - c2) / b2,
        (b2 - a2) / b2,
    );
    let (ca2, cb2, cg2) = (cos_a * cos_a, cos_b * cos_b, cos_g * cos_g);
    let coefficients = [
        (1.0 + amc).powi(2) - 4.0 * a2 / b2 * cg2,
        4.0 * (-amc * (1.0 + amc) * cos_b + 2.0 * a2 / b2 * cg2 * cos_b
            - (1.0 - apc) * cos_a * cos_g),
        2.0 * (amc * amc - 1.0 + 2.0 * amc * amc * cb2 + 2.0 * bmc * ca2
            - 4.0 * apc * cos_a * cos_b * cos_g
            + 2.0 * bma * cg2),
        4.0 * (amc * (1.0 - amc) * cos_b - (1.0 - apc) * cos_a * cos_g
            + 2.0 * c2 / b2 * ca2 * cos_b),
        (amc - 1.0).powi(2) - 4.0 * c2 / b2 * ca2,
    ];
    let world: Vec<Vector3<f64>> = points.to_vec();
    let all = [0, 1, 2];
    let unit = [1.0; 3];
    quartic_roots(coefficients)
        .into_iter()
        .filter_map(|v| {
            let denominator = 2.0 * (cos_g - v * cos_a);
            let u = ((amc - 1.0) * v * v - 2.0 * amc * cos_b * v + 1.0 + amc) / denominator;
            let d1 = 1.0 + v * v - 2.0 * v * cos_b;
            if !(u > 0.0 && v > 0.0 && d1 > 0.0 && u.is_finite()) {
                return None;
            }
            let s1 = (b2 / d1).sqrt();
            let cam: Vec<Vector3<f64>> = [s1, u * s1, v * s1]
                .iter()
                .zip(bearings)
                .map(|(s, j)| j * *s)
                .collect();
            kabsch(&world, &cam, &unit, &all)
        })
        .collect()
}

/// The pose of one sample: Grunert's solutions for its first three points, the one that puts
/// the fourth nearest its pixel. `None` where the sample is degenerate.
fn minimal_pnp(
    points: &PnpPoints<'_>,
    bearings_b: &[Vector3<f64>],
    cam_b: &RectifiedCamera,
    sample: &[usize; PNP_SAMPLE],
) -> Option<Isometry3<f64>> {
    let [i, j, k, check] = *sample;
    p3p_grunert(
        &[bearings_b[i], bearings_b[j], bearings_b[k]],
        &[points.at_m[i], points.at_m[j], points.at_m[k]],
    )
    .into_iter()
    .map(|pose| {
        let e = pixel_error(
            cam_b,
            &pose,
            &points.at_m[check],
            points.depth_sigma_m[check],
            points.pixels_b[check],
        );
        (pose, e)
    })
    .filter(|(_, e)| e.is_finite())
    .min_by(|x, y| x.1.total_cmp(&y.1))
    .map(|(pose, _)| pose)
}

/// PnP RANSAC (at most `iterations` three-point samples), then a least-squares fit on its inliers and
/// robust (Cauchy) refits, recounting the inliers under each refined pose. Errors, for the inlier
/// test and the fits alike, discount what each point's depth uncertainty explains. `None` when
/// RANSAC finds no model, the pose leaves fewer than four inliers, or the inputs differ in length.
pub fn pnp_ransac(
    points: &PnpPoints<'_>,
    cam_b: &RectifiedCamera,
    reprojection_px: f64,
    iterations: u32,
) -> Option<Solved> {
    let n = points.at_m.len();
    if n < 6 || points.pixels_b.len() != n || points.depth_sigma_m.len() != n {
        return None;
    }
    let bearings_b: Vec<Vector3<f64>> = points
        .pixels_b
        .iter()
        .map(|p| {
            Vector3::new(
                (p[0] - cam_b.cx_px) / cam_b.f_px,
                (p[1] - cam_b.cy_px) / cam_b.f_px,
                1.0,
            )
            .normalize()
        })
        .collect();
    let error_of = |pose: &Isometry3<f64>, i: usize| {
        pixel_error(
            cam_b,
            pose,
            &points.at_m[i],
            points.depth_sigma_m[i],
            points.pixels_b[i],
        )
    };
    // The inliers of a pose and their errors (px).
    let inliers_of = |pose: &Isometry3<f64>| -> (Vec<usize>, Vec<f64>) {
        (0..n)
            .map(|i| (i, error_of(pose, i)))
            .filter(|(_, e)| *e <= reprojection_px)
            .unzip()
    };
    // RANSAC over three-point samples, with the sample count adapted to the best inlier
    // fraction so far. The samples come from a fixed seed, so a pair gets the same verdict
    // whatever ran before it (OpenCV's solvePnPRansac, used before, draws from a thread-wide
    // generator), and the minimal solver runs in place: OpenCV's AP3P call cost about 50 µs
    // per sample.
    let mut rng = SimRng::new(0x0A93_9F3D);
    let mut best: Option<(Isometry3<f64>, usize)> = None;
    let mut needed = iterations as usize;
    let mut drawn = 0;
    while drawn < needed {
        drawn += 1;
        let sample: [usize; PNP_SAMPLE] = std::array::from_fn(|_| rng.index(n));
        if (1..PNP_SAMPLE).any(|j| sample[..j].contains(&sample[j])) {
            continue;
        }
        let Some(pose) = minimal_pnp(points, &bearings_b, cam_b, &sample) else {
            continue;
        };
        let count = (0..n)
            .filter(|&i| error_of(&pose, i) <= reprojection_px)
            .count();
        if best.as_ref().is_none_or(|(_, c)| count > *c) {
            best = Some((pose, count));
            needed = needed.min(samples_needed(count as f64 / n as f64, PNP_SAMPLE));
        }
    }
    let (start, _) = best?;
    let (inliers, _) = inliers_of(&start);
    if inliers.len() < 4 {
        return None;
    }
    // The minimal-sample pose can be rough: a least-squares fit first, so that the Cauchy
    // refits start inside their basin.
    let mut pose = refine_reprojection(points, cam_b, &inliers, start, Kernel::LeastSquares);
    for _ in 0..REFINE_ROUNDS {
        let (inliers, mut errors) = inliers_of(&pose);
        if inliers.len() < 4 {
            return None;
        }
        let scale = cauchy_scale(&mut errors, MEDIAN_PER_SIGMA);
        pose = refine_reprojection(points, cam_b, &inliers, pose, Kernel::Cauchy(scale));
    }
    let (inliers, _) = inliers_of(&pose);
    if inliers.len() < 4 {
        return None;
    }
    Some(Solved {
        cam_b_from_cam_a: pose,
        inliers,
    })
}

/// Least-squares rigid transform `b ≈ R a + t` over weighted point pairs (Kabsch).
fn kabsch(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    w: &[f64],
    idx: &[usize],
) -> Option<Isometry3<f64>> {
    let total: f64 = idx.iter().map(|&i| w[i]).sum();
    if idx.len() < 3 || total <= 0.0 {
        return None;
    }
    let ca = idx.iter().map(|&i| a[i] * w[i]).sum::<Vector3<f64>>() / total;
    let cb = idx.iter().map(|&i| b[i] * w[i]).sum::<Vector3<f64>>() / total;
    let mut h = Matrix3::zeros();
    for &i in idx {
        h += w[i] * (a[i] - ca) * (b[i] - cb).transpose();
    }
    let svd = h.svd(true, true);
    let (u, v_t) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (v_t.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = v_t.transpose() * d * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cb - rot * ca;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// Stereo measurement (u, v, disparity) of a point in a rectified camera.
fn stereo_measurement(cam: &RectifiedCamera, p: &Vector3<f64>) -> Option<Vector3<f64>> {
    let uv = project(cam, p)?;
    Some(Vector3::new(uv[0], uv[1], cam.f_px * cam.baseline_m / p.z))
}

/// Gauss–Newton refinement of `b_from_a` on the stereo measurement errors of the pairs `idx`, in
/// both keyframes: B's (u, v, disparity) of its point vs of A's moved point, and the same in A.
/// Stereo noise is about isotropic in those pixel units, while in metres it grows with depth
/// squared along the viewing ray, which a plain 3-D least-squares fit ignores.
fn refine_stereo(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    cam_a: &RectifiedCamera,
    cam_b: &RectifiedCamera,
    idx: &[usize],
    start: Isometry3<f64>,
) -> Isometry3<f64> {
    let meas_a: Vec<Option<Vector3<f64>>> =
        a.iter().map(|p| stereo_measurement(cam_a, p)).collect();
    let meas_b: Vec<Option<Vector3<f64>>> =
        b.iter().map(|p| stereo_measurement(cam_b, p)).collect();
    let residuals = |pose: &Isometry3<f64>| -> Vec<f64> {
        let inv = pose.inverse();
        let mut r = Vec::with_capacity(idx.len() * 6);
        for &i in idx {
            let to_b = stereo_measurement(cam_b, &(pose * Point3::from(a[i])).coords);
            let to_a = stereo_measurement(cam_a, &(inv * Point3::from(b[i])).coords);
            for (m, own) in [(to_b, meas_b[i]), (to_a, meas_a[i])] {
                let d = match (m, own) {
                    (Some(m), Some(o)) => m - o,
                    _ => Vector3::zeros(),
                };
                r.extend_from_slice(d.as_slice());
            }
        }
        r
    };
    let perturb = |pose: &Isometry3<f64>, delta: &Vector6<f64>| {
        Isometry3::new(
            delta.fixed_rows::<3>(0).into_owned(),
            delta.fixed_rows::<3>(3).into_owned(),
        ) * pose
    };
    // Iteratively reweighted: a Cauchy weight per stereo measurement (3 residuals), its scale
    // from the median error as in the PnP refinement (the median norm of a 3-D Gaussian is
    // 1.538 σ).
    let weights = |r: &[f64]| -> Vec<f64> {
        let norms: Vec<f64> = r
            .chunks_exact(3)
            .map(|c| (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt())
            .collect();
        let scale = cauchy_scale(&mut norms.clone(), STEREO_MEDIAN_PER_SIGMA);
        norms
            .into_iter()
            .map(|n| 1.0 / (1.0 + (n / scale).powi(2)))
            .collect()
    };
    let weighted_cost = |r: &[f64], w: &[f64]| -> f64 {
        r.chunks_exact(3)
            .zip(w)
            .map(|(c, w)| w * (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]))
            .sum()
    };
    let mut pose = start;
    let mut r = residuals(&pose);
    for _ in 0..10 {
        let w = weights(&r);
        let cost = weighted_cost(&r, &w);
        let eps = 1e-6;
        let mut jac = nalgebra::DMatrix::<f64>::zeros(r.len(), 6);
        for k in 0..6 {
            let mut d = Vector6::zeros();
            d[k] = eps;
            let rk = residuals(&perturb(&pose, &d));
            for (row, (x, y)) in rk.iter().zip(&r).enumerate() {
                jac[(row, k)] = (x - y) / eps * w[row / 3].sqrt();
            }
        }
        let rv = nalgebra::DVector::from_iterator(
            r.len(),
            r.iter().enumerate().map(|(row, x)| x * w[row / 3].sqrt()),
        );
        let jtj = jac.transpose() * &jac;
        let jtr = jac.transpose() * rv;
        let Some(step) = jtj.cholesky().map(|c| c.solve(&(-jtr))) else {
            break;
        };
        let step = Vector6::from_column_slice(step.as_slice());
        let next = perturb(&pose, &step);
        let rn = residuals(&next);
        let cn = weighted_cost(&rn, &w);
        // Stop unless the step lowered the cost (a NaN cost stops as well).
        if cn.partial_cmp(&cost) != Some(std::cmp::Ordering::Less) {
            break;
        }
        let converged = cost - cn < 1e-9 * cost;
        pose = next;
        r = rn;
        if converged {
            break;
        }
    }
    pose
}

/// 3-D–3-D alignment of A's points onto B's inside RANSAC (closed-form Kabsch on 3-point
/// samples). Errors are measured where stereo noise is about isotropic: as the distance (px)
/// between B's stereo measurements (u, v, disparity) of its own point and of A's moved point.
/// The inliers' fit is then refined by [`refine_stereo`].
pub fn rigid_ransac(
    points_a_m: &[Vector3<f64>],
    points_b_m: &[Vector3<f64>],
    cam_a: &RectifiedCamera,
    cam_b: &RectifiedCamera,
    max_error_px: f64,
    iterations: u32,
) -> Option<Solved> {
    let n = points_a_m.len();
    if n < 3 {
        return None;
    }
    let meas_b: Vec<Option<Vector3<f64>>> = points_b_m
        .iter()
        .map(|p| stereo_measurement(cam_b, p))
        .collect();
    let inlier = |pose: &Isometry3<f64>, i: usize| {
        let moved = (pose * Point3::from(points_a_m[i])).coords;
        match (stereo_measurement(cam_b, &moved), meas_b[i]) {
            (Some(m), Some(mb)) => (m - mb).norm() <= max_error_px,
            _ => false,
        }
    };
    let inliers_of =
        |pose: &Isometry3<f64>| -> Vec<usize> { (0..n).filter(|&i| inlier(pose, i)).collect() };
    let unit = vec![1.0; n];
    let mut rng = SimRng::new(0x5EED);
    let mut best: Vec<usize> = Vec::new();
    // As PnP's RANSAC: at most `iterations` samples, fewer once the best inlier fraction says
    // one clean sample has been drawn with RANSAC_CONFIDENCE.
    let mut needed = iterations as usize;
    let mut drawn = 0;
    while drawn < needed {
        drawn += 1;
        let s = [rng.index(n), rng.index(n), rng.index(n)];
        if s[0] == s[1] || s[1] == s[2] || s[0] == s[2] {
            continue;
        }
        let Some(pose) = kabsch(points_a_m, points_b_m, &unit, &s) else {
            continue;
        };
        // Counted first: the inlier list is built only for a new best sample.
        let count = (0..n).filter(|&i| inlier(&pose, i)).count();
        if count > best.len() {
            needed = needed.min(samples_needed(count as f64 / n as f64, 3));
            best = inliers_of(&pose);
        }
    }
    let mut pose = kabsch(points_a_m, points_b_m, &unit, &best)?;
    for _ in 0..2 {
        pose = refine_stereo(points_a_m, points_b_m, cam_a, cam_b, &best, pose);
        best = inliers_of(&pose);
        if best.len() < 3 {
            return None;
        }
    }
    Some(Solved {
        cam_b_from_cam_a: pose,
        inliers: best,
    })
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;

    /// An EuRoC-sized rectified camera for the geometry tests.
    pub(in crate::geometry) fn camera() -> RectifiedCamera {
        RectifiedCamera {
            width_px: 752,
            height_px: 480,
            f_px: 450.0,
            cx_px: 376.0,
            cy_px: 240.0,
            baseline_m: 0.11,
            body_from_cam: Isometry3::identity(),
        }
    }

    /// A wall 2.5 m ahead seen from A, and B moved sideways and turned.
    fn wall_scene() -> (Vec<Vector3<f64>>, Isometry3<f64>, Vec<[f64; 2]>) {
        let cam = camera();
        let truth = Isometry3::new(Vector3::new(0.3, -0.05, 0.1), Vector3::new(0.0, 0.2, 0.02));
        let points: Vec<Vector3<f64>> = (0..400)
            .map(|i| {
                Vector3::new(
                    (i % 20) as f64 * 0.15 - 1.5,
                    (i / 20) as f64 * 0.1 - 1.0,
                    2.5,
                )
            })
            .collect();
        let pixels = points
            .iter()
            .map(|p| project(&cam, &(truth * Point3::from(*p)).coords).unwrap_or([0.0, 0.0]))
            .collect();
        (points, truth, pixels)
    }

    /// Grunert's solver on random well-spread samples: one of its solutions is the true pose.
    #[test]
    fn three_point_pose_recovers_random_poses() {
        let mut rng = SimRng::new(11);
        let mut uniform = |lo: f64, hi: f64| lo + (hi - lo) * rng.index(1_000_000) as f64 / 1e6;
        let mut found = 0;
        let trials = 200;
        for _ in 0..trials {
            let truth = Isometry3::new(
                Vector3::new(uniform(-0.5, 0.5), uniform(-0.5, 0.5), uniform(-0.5, 0.5)),
                Vector3::new(uniform(-0.4, 0.4), uniform(-0.4, 0.4), uniform(-0.4, 0.4)),
            );
            let points: [Vector3<f64>; 3] = std::array::from_fn(|_| {
                Vector3::new(uniform(-1.5, 1.5), uniform(-1.0, 1.0), uniform(2.0, 4.0))
            });
            let bearings = points.map(|p| (truth * Point3::from(p)).coords.normalize());
            let best = p3p_grunert(&bearings, &points)
                .iter()
                .map(|g| {
                    let d = g.inverse() * truth;
                    d.translation.vector.norm() + d.rotation.angle()
                })
                .fold(f64::INFINITY, f64::min);
            if best < 1e-6 {
                found += 1;
            }
        }
        assert_eq!(found, trials, "true pose among the solutions");
    }

    #[test]
    fn refinement_converges_to_exact_correspondences() {
        let (points, truth, pixels) = wall_scene();
        let idx: Vec<usize> = (0..points.len()).collect();
        let start = Isometry3::new(
            Vector3::new(0.02, 0.01, -0.03),
            Vector3::new(0.01, -0.01, 0.0),
        ) * truth;
        for kernel in [Kernel::LeastSquares, Kernel::Cauchy(0.5)] {
            let exact = vec![0.0; points.len()];
            let input = PnpPoints {
                at_m: &points,
                depth_sigma_m: &exact,
                pixels_b: &pixels,
            };
            let got = refine_reprojection(&input, &camera(), &idx, start, kernel);
            let d = got.inverse() * truth;
            assert!(
                d.translation.vector.norm() < 1e-9 && d.rotation.angle() < 1e-9,
                "{d:?}"
            );
        }
    }

    /// A tenth of the matches sit 1.8 px off, all the same way (inside the 2 px inlier gate):
    /// least squares follows them, the Cauchy kernel barely does.
    #[test]
    fn cauchy_refinement_resists_a_tail_of_shifted_keypoints() {
        let (points, truth, mut pixels) = wall_scene();
        for p in pixels.iter_mut().step_by(10) {
            p[0] += 1.8;
        }
        let idx: Vec<usize> = (0..points.len()).collect();
        let exact = vec![0.0; points.len()];
        let input = PnpPoints {
            at_m: &points,
            depth_sigma_m: &exact,
            pixels_b: &pixels,
        };
        let error = |kernel| {
            let got = refine_reprojection(&input, &camera(), &idx, truth, kernel);
            (got.inverse() * truth).translation.vector.norm()
        };
        let (ls, robust) = (error(Kernel::LeastSquares), error(Kernel::Cauchy(0.5)));
        assert!(robust < ls / 5.0, "least squares {ls} m, Cauchy {robust} m");
    }

    /// B turned 45° from A: A's stereo depths, off by their usual noise along A's rays, land
    /// several pixels sideways in B. Taken as exact, most true matches fail the 2 px gate and
    /// the few left pull the pose; with the depth uncertainty discounted they stay, and the pose
    /// is closer.
    #[test]
    fn depth_uncertainty_keeps_oblique_matches_and_improves_the_pose() {
        let cam = camera();
        let disparity_sigma_px = 0.5;
        let truth = Isometry3::new(
            Vector3::new(1.2, 0.0, 0.4),
            Vector3::new(0.0, -45f64.to_radians(), 0.0),
        );
        let mut rng = SimRng::new(5);
        let (mut at_m, mut sigma_m, mut pixels) = (Vec::new(), Vec::new(), Vec::new());
        for i in 0..300 {
            let exact = Vector3::new(
                (i % 20) as f64 * 0.1 - 1.0,
                (i / 20) as f64 * 0.1 - 0.75,
                2.5 + (i % 7) as f64 * 0.1,
            );
            let Some(uv) = project(&cam, &(truth * Point3::from(exact)).coords) else {
                continue;
            };
            let sigma = exact.z * exact.z * disparity_sigma_px / (cam.f_px * cam.baseline_m);
            let depth = exact.z + sigma * rng.normal();
            at_m.push(exact * (depth / exact.z));
            sigma_m.push(sigma);
            pixels.push([uv[0] + 0.3 * rng.normal(), uv[1] + 0.3 * rng.normal()]);
        }
        let exact = vec![0.0; at_m.len()];
        let solve = |depth_sigma_m: &[f64]| {
            let input = PnpPoints {
                at_m: &at_m,
                depth_sigma_m,
                pixels_b: &pixels,
            };
            let solved = pnp_ransac(&input, &cam, 2.0, 200).expect("a pose");
            let d = solved.cam_b_from_cam_a.inverse() * truth;
            (solved.inliers.len(), d.rotation.angle().to_degrees())
        };
        let (plain_inliers, plain_deg) = solve(&exact);
        let (aware_inliers, aware_deg) = solve(&sigma_m);
        assert!(
            aware_inliers as f64 >= 0.9 * at_m.len() as f64
                && aware_inliers > plain_inliers * 3 / 2,
            "{aware_inliers} inliers with the depth discount, {plain_inliers} without, of {}",
            at_m.len()
        );
        assert!(
            aware_deg < plain_deg,
            "rotation error {aware_deg}° with the discount, {plain_deg}° without"
        );
    }

    #[test]
    fn kabsch_recovers_a_known_motion() {
        let truth = Isometry3::from_parts(
            Translation3::new(0.3, -0.1, 0.2),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.7),
        );
        let a: Vec<Vector3<f64>> = (0..20)
            .map(|i| {
                Vector3::new(
                    (i % 5) as f64 - 2.0,
                    (i / 5) as f64 - 1.5,
                    3.0 + (i % 3) as f64,
                )
            })
            .collect();
        let b: Vec<Vector3<f64>> = a
            .iter()
            .map(|p| (truth * Point3::from(*p)).coords)
            .collect();
        let idx: Vec<usize> = (0..a.len()).collect();
        let got = kabsch(&a, &b, &vec![1.0; a.len()], &idx).map(|g| {
            (g.inverse() * truth).translation.vector.norm() + (g.inverse() * truth).rotation.angle()
        });
        assert!(got.is_some_and(|e| e < 1e-9), "{got:?}");
    }
}
