//! Turned views of a relocalising query: its left image as the camera turned about its vertical
//! axis would see it, with ORB features and stereo depth ([`TurnedView`]).

use nalgebra::Vector3;
use opencv::core::Mat;

use super::frontend::StereoFrontend;
use super::orb::{Placement, detect};
use super::stereo::{self, gray_view};
use super::{GeometryError, KeyframeFeatures, RectifiedCamera, cv_err};

impl StereoFrontend {
    /// ORB on the raw left image turned by each of `yaws_deg`, with stereo depth from the raw
    /// pair (see [`TurnedView`]).
    pub fn turned_views(
        &mut self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
        yaws_deg: &[f64],
    ) -> Result<Vec<TurnedView>, GeometryError> {
        let (rect, r_rect) = self.rectified(left, right, width, height)?;
        let cfg = self.stereo_config();
        let fb = (self.camera.f_px * self.camera.baseline_m) as f32;
        let cam = self.camera.clone();
        let size = opencv::core::Size::new(cam.width_px as i32, cam.height_px as i32);
        let cap = self.params.orb_features as usize;
        let mut views = Vec::with_capacity(yaws_deg.len());
        for &yaw_deg in yaws_deg {
            let h = turn_homography(&cam, yaw_deg);
            let rows: Vec<[f64; 3]> = (0..3).map(|r| [h[(r, 0)], h[(r, 1)], h[(r, 2)]]).collect();
            let h_mat = Mat::from_slice_2d(&rows).map_err(cv_err("the turn homography"))?;
            let mut turned = Mat::default();
            opencv::imgproc::warp_perspective(
                &rect,
                &mut turned,
                &h_mat,
                size,
                opencv::imgproc::INTER_LINEAR,
                opencv::core::BORDER_CONSTANT,
                opencv::core::Scalar::all(0.0),
            )
            .map_err(cv_err("turning the image"))?;
            let Some(rect_from_turned) = h.try_inverse() else {
                continue;
            };
            let (kps, descriptors) = detect(&mut self.orb, &turned, cap, Placement::CornerPoint)?;
            let size_px = [cam.width_px as f32, cam.height_px as f32];
            let (mut keypoints_px, mut kept) =
                (Vec::with_capacity(kps.len()), Vec::with_capacity(kps.len()));
            for (k, d) in kps.iter().zip(descriptors) {
                let turned = [k.x_px, k.y_px];
                if let Some(p) = map_px(&rect_from_turned, turned)
                    && covers_turned(&rect_from_turned, size_px, turned)
                {
                    keypoints_px.push(p);
                    kept.push(d);
                }
            }
            // The turned descriptors do not describe the right image: depth by patch search.
            let depth_m = stereo::disparities_by_search(
                gray_view(&rect)?,
                gray_view(&r_rect)?,
                &keypoints_px,
                &cfg,
            )
            .iter()
            .map(|d| d.map_or(f32::NAN, |d| fb / d))
            .collect();
            views.push(TurnedView {
                yaw_deg,
                turned_from_rect: h,
                rect_from_turned,
                size_px,
                features: KeyframeFeatures::from_parts(cam.clone(), keypoints_px, kept, depth_m)?,
            });
        }
        Ok(views)
    }
}

/// Half the side of ORB's descriptor patch (31 px).
const ORB_PATCH_RADIUS_PX: f32 = 16.0;

/// ORB features of the rectified left image as the same camera, turned about its own vertical
/// (y, image-down) axis by `yaw_deg`, would see them: the image warped by the rotation
/// homography K·Rᵀ·K⁻¹, exact for any scene since the centre does not move. A revisit at a
/// large heading change sees the old place foreshortened, and ORB, which is not affine
/// invariant, matches it poorly; turned towards it, the place looks nearly as it did. Only the
/// current query keyframe has these (they are never stored).
#[derive(Clone, Debug, PartialEq)]
pub struct TurnedView {
    /// Positive: turned towards the image's right.
    pub yaw_deg: f64,
    /// [`turn_homography`] and its inverse.
    turned_from_rect: nalgebra::Matrix3<f64>,
    rect_from_turned: nalgebra::Matrix3<f64>,
    size_px: [f32; 2],
    /// Its features placed in the rectified left image, with the turned descriptors and their
    /// own stereo depth: what the check of a candidate against it reads.
    pub features: KeyframeFeatures,
}

impl TurnedView {
    /// Whether the turned view could hold a feature at `px` of the rectified image: the point
    /// lies in the turned image and the whole ORB patch around it there came from inside the
    /// rectified image (the black beyond its turned border holds no features, and makes
    /// corners of its own, which are dropped).
    pub fn covers(&self, px: [f32; 2]) -> bool {
        map_px(&self.turned_from_rect, px)
            .is_some_and(|q| covers_turned(&self.rect_from_turned, self.size_px, q))
    }
}

/// Whether pixel `q` of a turned image of `size_px` could hold a feature: it lies in the image
/// and the ORB patch around it maps back (`rect_from_turned`) inside the rectified image.
fn covers_turned(
    rect_from_turned: &nalgebra::Matrix3<f64>,
    size_px: [f32; 2],
    q: [f32; 2],
) -> bool {
    let [w, h] = size_px;
    let r = ORB_PATCH_RADIUS_PX;
    let inside = |p: [f32; 2]| p[0] >= 0.0 && p[1] >= 0.0 && p[0] < w && p[1] < h;
    inside(q)
        && [(-r, -r), (r, -r), (-r, r), (r, r)]
            .iter()
            .all(|&(dx, dy)| map_px(rect_from_turned, [q[0] + dx, q[1] + dy]).is_some_and(inside))
}

/// Rectified left pixel → pixel of the camera turned by `yaw_deg` about its y axis.
fn turn_homography(cam: &RectifiedCamera, yaw_deg: f64) -> nalgebra::Matrix3<f64> {
    let k = nalgebra::Matrix3::new(
        cam.f_px, 0.0, cam.cx_px, 0.0, cam.f_px, cam.cy_px, 0.0, 0.0, 1.0,
    );
    let k_inv = nalgebra::Matrix3::new(
        1.0 / cam.f_px,
        0.0,
        -cam.cx_px / cam.f_px,
        0.0,
        1.0 / cam.f_px,
        -cam.cy_px / cam.f_px,
        0.0,
        0.0,
        1.0,
    );
    // The turned camera's frame is the original's rotated by `turned_from_cam⁻¹`.
    let cam_from_turned =
        nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), yaw_deg.to_radians());
    k * cam_from_turned.matrix().transpose() * k_inv
}

/// A pixel through a homography; `None` where it maps to infinity.
fn map_px(h: &nalgebra::Matrix3<f64>, p: [f32; 2]) -> Option<[f32; 2]> {
    let q = h * Vector3::new(f64::from(p[0]), f64::from(p[1]), 1.0);
    (q.z.abs() > 1e-9).then(|| [(q.x / q.z) as f32, (q.y / q.z) as f32])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn turn_homography_is_the_view_of_the_turned_camera() {
        let cam = crate::geometry::pose::tests::camera();
        let project = |p: Vector3<f64>| {
            [
                (cam.f_px * p.x / p.z + cam.cx_px) as f32,
                (cam.f_px * p.y / p.z + cam.cy_px) as f32,
            ]
        };
        for yaw_deg in [-45.0, 30.0] {
            let h = turn_homography(&cam, yaw_deg);
            // The turned camera's frame: the original's rotated about its y axis.
            let cam_from_turned =
                nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), f64::to_radians(yaw_deg));
            for x in [Vector3::new(0.4, -0.3, 3.0), Vector3::new(-1.0, 0.5, 2.0)] {
                let seen = project(cam_from_turned.inverse() * x);
                let mapped = map_px(&h, project(x)).unwrap_or([f32::NAN; 2]);
                assert!(
                    (seen[0] - mapped[0]).hypot(seen[1] - mapped[1]) < 1e-3,
                    "{yaw_deg}°: {mapped:?}, the turned camera sees {seen:?}"
                );
            }
        }
        // Turned to the right, what was straight ahead appears left of centre.
        let ahead = map_px(
            &turn_homography(&cam, 30.0),
            [cam.cx_px as f32, cam.cy_px as f32],
        );
        assert!(
            ahead.is_some_and(|p| p[0] < cam.cx_px as f32 - 100.0),
            "{ahead:?}"
        );
    }
}
