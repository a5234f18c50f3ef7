//! What a keyframe keeps for later loop checks, compactly: its rectified camera, keypoints,
//! ORB descriptors and stereo depths.

use nalgebra::Vector3;

use super::{GeometryError, RectifiedCamera, back_project};

/// What a keyframe keeps for later loop checks: about 44 bytes per feature (pixel 8, descriptor
/// 32, depth 4), so 1000 features take 44 KB.
#[derive(Clone, Debug, PartialEq)]
pub struct KeyframeFeatures {
    camera: RectifiedCamera,
    /// Keypoints in the rectified left image (px).
    keypoints_px: Vec<[f32; 2]>,
    /// 256-bit ORB descriptors.
    descriptors: Vec<[u8; 32]>,
    /// Depth along the rectified optical axis (m); NaN where stereo gave none.
    depth_m: Vec<f32>,
}

impl KeyframeFeatures {
    /// Assembles features from stored parts, checking they belong together.
    pub fn from_parts(
        camera: RectifiedCamera,
        keypoints_px: Vec<[f32; 2]>,
        descriptors: Vec<[u8; 32]>,
        depth_m: Vec<f32>,
    ) -> Result<Self, GeometryError> {
        if keypoints_px.len() != descriptors.len() || keypoints_px.len() != depth_m.len() {
            return Err(GeometryError::Features(format!(
                "{} keypoints, {} descriptors, {} depths",
                keypoints_px.len(),
                descriptors.len(),
                depth_m.len()
            )));
        }
        let (w, h) = (camera.width_px as f32, camera.height_px as f32);
        if let Some(p) = keypoints_px
            .iter()
            .find(|p| !(p[0] >= 0.0 && p[0] < w && p[1] >= 0.0 && p[1] < h))
        {
            return Err(GeometryError::Features(format!(
                "keypoint {p:?} lies outside the {w}x{h} image"
            )));
        }
        if let Some(d) = depth_m
            .iter()
            .find(|d| !d.is_nan() && (!d.is_finite() || **d <= 0.0))
        {
            return Err(GeometryError::Features(format!(
                "depth {d} m is neither positive nor NaN"
            )));
        }
        Ok(KeyframeFeatures {
            camera,
            keypoints_px,
            descriptors,
            depth_m,
        })
    }

    pub fn camera(&self) -> &RectifiedCamera {
        &self.camera
    }

    pub fn keypoints_px(&self) -> &[[f32; 2]] {
        &self.keypoints_px
    }

    pub fn descriptors(&self) -> &[[u8; 32]] {
        &self.descriptors
    }

    pub fn depths_m(&self) -> &[f32] {
        &self.depth_m
    }

    pub fn len(&self) -> usize {
        self.keypoints_px.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keypoints_px.is_empty()
    }

    /// Features with a stereo depth.
    pub fn with_depth(&self) -> usize {
        self.depth_m.iter().filter(|d| d.is_finite()).count()
    }

    /// Feature `i` as a 3-D point in the rectified left camera frame, if it has depth.
    pub fn point_cam_m(&self, i: usize) -> Option<Vector3<f64>> {
        let d = *self.depth_m.get(i)?;
        d.is_finite()
            .then(|| back_project(&self.camera, self.keypoints_px[i], d))
    }

    /// Heap bytes held (what the keyframe store pays per keyframe).
    pub fn stored_bytes(&self) -> usize {
        self.len() * (8 + 32 + 4)
    }
}
