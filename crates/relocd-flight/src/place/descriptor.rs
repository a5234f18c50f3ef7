//! Whole-image place descriptor: a keyframe's mono8 image -> a unit-length vector whose dot
//! product with another keyframe's says how likely they show the same place.
//!
//! Any ONNX model with the contract of `model/relocd_model.py` can be used (`descriptor.model_path`):
//! one float32 input `[1, 3, H, W]` (RGB in [0, 1]; H and W fixed to the configured size or
//! dynamic) and one float32 output `[1, D]`. The model is loaded and run once on a test image at
//! start-up, so a corrupt file, a wrong contract or a non-normalised output fails there and not
//! at the first keyframe.

use std::path::{Path, PathBuf};

use ndarray::Array4;
use opencv::core::{CV_8UC1, Mat, Size};
use opencv::imgproc;
use opencv::prelude::*;

use crate::place::onnx_runtime::{OnnxError, OnnxModel, runtime};
use relocd_core::params::DescriptorParams;

/// Largest accepted deviation of a descriptor's L2 norm from 1.
pub const UNIT_NORM_TOLERANCE: f32 = 1e-3;

#[derive(Debug, thiserror::Error)]
pub enum DescriptorError {
    #[error(transparent)]
    Onnx(#[from] OnnxError),
    #[error("descriptor model {path}: {message}")]
    Contract { path: PathBuf, message: String },
    #[error("descriptor input image: {0}")]
    Image(String),
    #[error("OpenCV failed while {what}: {message}")]
    OpenCv { what: &'static str, message: String },
}

fn cv_err(what: &'static str) -> impl Fn(opencv::Error) -> DescriptorError {
    move |e| DescriptorError::OpenCv {
        what,
        message: e.to_string(),
    }
}

/// The model file `descriptor.model_path` names, and why it is that one: empty means the
/// shipped model of this layout ([`relocd_core::install`]); a file's relative paths were made
/// absolute when it was loaded, so one still relative came from the command line (the working
/// folder).
pub fn resolve_model_path(model_path: &str) -> (PathBuf, String) {
    if model_path.trim().is_empty() {
        let (p, origin) = relocd_core::install::layout().default_model();
        return (p, format!("shipped model ({origin})"));
    }
    let p = Path::new(model_path);
    let abs = std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf());
    (abs, "descriptor.model_path".to_string())
}

/// The descriptor network with its ONNX Runtime session (one per process stage, reused).
pub struct Descriptor {
    model: OnnxModel,
    width_px: u32,
    height_px: u32,
    dim: usize,
    input: Array4<f32>,
    /// SHA-256 of the model file and the input size: descriptors of two identities are not
    /// comparable (a map records the one that made it).
    identity: String,
}

/// `sha256:HEX@WxH` of a model file read for an input of `width_px` x `height_px`.
pub fn model_identity(
    path: &Path,
    width_px: u32,
    height_px: u32,
) -> Result<String, DescriptorError> {
    use sha2::{Digest, Sha256};
    let bytes = std::fs::read(path).map_err(|e| DescriptorError::Contract {
        path: path.to_path_buf(),
        message: format!("cannot read the model file to hash it: {e}"),
    })?;
    let hex: String = Sha256::digest(&bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Ok(format!("sha256:{hex}@{width_px}x{height_px}"))
}

impl Descriptor {
    /// Loads the model named by the parameters and checks it (see the module doc).
    pub fn load(params: &DescriptorParams) -> Result<Descriptor, DescriptorError> {
        Self::open(
            &resolve_model_path(&params.model_path).0,
            &params.ort_library,
            params.input_width,
            params.input_height,
            params.threads as usize,
            params.execution_provider,
        )
    }

    /// Loads `path` for `width_px` x `height_px` inputs on `threads` intra-op threads of
    /// `provider`.
    pub fn open(
        path: &Path,
        ort_library: &str,
        width_px: u32,
        height_px: u32,
        threads: usize,
        provider: relocd_core::params::ExecutionProvider,
    ) -> Result<Descriptor, DescriptorError> {
        let rt = runtime(ort_library)?;
        let model = OnnxModel::load(rt, path, threads, provider)?;
        let contract = |message: String| DescriptorError::Contract {
            path: path.to_path_buf(),
            message,
        };
        let fits = |declared: i64, want: i64| declared == -1 || declared == want;
        let want_in = [1, 3, i64::from(height_px), i64::from(width_px)];
        if model.input_shape.len() != 4
            || !model
                .input_shape
                .iter()
                .zip(want_in)
                .all(|(&d, w)| fits(d, w))
        {
            return Err(contract(format!(
                "input must be float32 [1, 3, {height_px}, {width_px}] (NCHW; dynamic H/W allowed), the model declares {:?}",
                model.input_shape
            )));
        }
        let dim = match model.output_shape.as_slice() {
            [b, d] if fits(*b, 1) && *d > 0 => *d as usize,
            other => {
                return Err(contract(format!(
                    "output must be float32 [1, D] with a fixed descriptor dimension D, the model declares {other:?}"
                )));
            }
        };
        let identity = model_identity(path, width_px, height_px)?;
        let mut descriptor = Descriptor {
            model,
            width_px,
            height_px,
            dim,
            input: Array4::zeros((1, 3, height_px as usize, width_px as usize)),
            identity,
        };
        // A textured test image: a constant one could make a model's output degenerate.
        let probe: Vec<u8> = (0..height_px * width_px)
            .map(|i| ((i % width_px) * 7 + (i / width_px) * 3) as u8)
            .collect();
        let probe = Mat::new_rows_cols_with_data(height_px as i32, width_px as i32, &probe)
            .and_then(|m| m.try_clone())
            .map_err(cv_err("making the start-up test image"))?;
        descriptor.describe(&probe).map_err(|e| match e {
            DescriptorError::Contract { message, .. } => {
                contract(format!("start-up test run: {message}"))
            }
            other => other,
        })?;
        tracing::info!(
            path = %path.display(),
            dim,
            width_px,
            height_px,
            threads,
            "descriptor model loaded"
        );
        Ok(descriptor)
    }

    /// The model's identity: `sha256:HEX@WxH` of the model file and the network input size.
    pub fn identity(&self) -> &str {
        &self.identity
    }

    /// Descriptor dimension D.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Network input size (width, height) in pixels.
    pub fn input_size_px(&self) -> (u32, u32) {
        (self.width_px, self.height_px)
    }

    pub fn model(&self) -> &OnnxModel {
        &self.model
    }

    /// The network alone on the input [`Self::describe`] filled last (for `relocd bench
    /// keyframe`, which times ONNX Runtime apart from the resize and the input copy).
    pub fn rerun_network(&mut self) -> Result<(), DescriptorError> {
        self.model.run(self.input.view().into_dyn())?;
        Ok(())
    }

    /// Resizes a mono8 image to the network input size: area averaging when shrinking (no
    /// aliasing), bilinear when enlarging.
    pub fn preprocess(&self, mono8: &Mat) -> Result<Mat, DescriptorError> {
        if mono8.typ() != CV_8UC1 || mono8.empty() {
            return Err(DescriptorError::Image(format!(
                "expected a non-empty mono8 (CV_8UC1) image, found type {} of {}x{}",
                mono8.typ(),
                mono8.cols(),
                mono8.rows()
            )));
        }
        let (w, h) = (self.width_px as i32, self.height_px as i32);
        if mono8.cols() == w && mono8.rows() == h {
            return mono8.try_clone().map_err(cv_err("copying the image"));
        }
        let shrink = mono8.cols() > w || mono8.rows() > h;
        let mut out = Mat::default();
        imgproc::resize(
            mono8,
            &mut out,
            Size::new(w, h),
            0.0,
            0.0,
            if shrink {
                imgproc::INTER_AREA
            } else {
                imgproc::INTER_LINEAR
            },
        )
        .map_err(cv_err("resizing the image"))?;
        Ok(out)
    }

    /// The unit-length descriptor of a mono8 image of any size.
    pub fn describe(&mut self, mono8: &Mat) -> Result<Vec<f32>, DescriptorError> {
        let resized = self.preprocess(mono8)?;
        let (w, h) = (self.width_px as usize, self.height_px as usize);
        // The grey value in all three channels (the model normalises with ImageNet stats):
        // the first plane is filled row by row, the other two are copies of it.
        let input = self.input.as_slice_mut().ok_or_else(|| {
            DescriptorError::Image("the input tensor is not contiguous".to_string())
        })?;
        let (grey, copies) = input.split_at_mut(w * h);
        for (r, out) in grey.chunks_exact_mut(w).enumerate() {
            let row = resized
                .at_row::<u8>(r as i32)
                .map_err(cv_err("reading the resized image"))?;
            if row.len() < w {
                return Err(DescriptorError::Image(format!(
                    "resized row {r} has {} pixels, expected {w}",
                    row.len()
                )));
            }
            for (o, &v) in out.iter_mut().zip(row) {
                *o = f32::from(v) / 255.0;
            }
        }
        for plane in copies.chunks_exact_mut(w * h) {
            plane.copy_from_slice(grey);
        }
        let out = self.model.run(self.input.view().into_dyn())?;
        let path = self.model.path().to_path_buf();
        let v: Vec<f32> = out.iter().copied().collect();
        if v.len() != self.dim {
            return Err(DescriptorError::Contract {
                path,
                message: format!(
                    "output has {} values, expected D = {} (shape {:?})",
                    v.len(),
                    self.dim,
                    out.shape()
                ),
            });
        }
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        if !norm.is_finite() || (norm - 1.0).abs() > UNIT_NORM_TOLERANCE {
            return Err(DescriptorError::Contract {
                path,
                message: format!(
                    "descriptor has L2 norm {norm}, expected unit length (tolerance {UNIT_NORM_TOLERANCE}); the model must end with L2 normalisation"
                ),
            });
        }
        Ok(v)
    }
}
