//! Finding and starting ONNX Runtime, and running single-input, single-output f32 models on it.
//!
//! relocd links ONNX Runtime at run time (`ort`'s `load-dynamic`), so the same binary runs on a
//! desktop with the PyPI wheel's library and on a Jetson with NVIDIA's build. The library is
//! looked for in a fixed order and the daemon says which one it took.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

use ndarray::{ArrayD, ArrayViewD};

use ort::session::Session;
use ort::value::TensorRef;
use relocd_core::params::ExecutionProvider;

/// Environment variable that names the ONNX Runtime library (the same one `ort` itself reads).
pub const ORT_DYLIB_ENV: &str = "ORT_DYLIB_PATH";

/// The checkout's own virtualenv, made by `setup.sh`.
pub const PROJECT_VENV: &str = ".venv";

/// Where the runtime library was found.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RuntimeSource {
    EnvVar,
    Params,
    ProjectVenv,
}

impl fmt::Display for RuntimeSource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            RuntimeSource::EnvVar => "environment variable ORT_DYLIB_PATH",
            RuntimeSource::Params => "parameter descriptor.ort_library",
            RuntimeSource::ProjectVenv => "the project's .venv (onnxruntime wheel)",
        })
    }
}

#[derive(Clone, Debug)]
pub struct LocatedRuntime {
    pub path: PathBuf,
    pub source: RuntimeSource,
}

#[derive(Debug, thiserror::Error, Clone)]
pub enum OnnxError {
    #[error(
        "ONNX Runtime library not found; looked for: {0}. Point {ORT_DYLIB_ENV} or descriptor.ort_library at libonnxruntime.so (in a checkout, ./setup.sh installs one)"
    )]
    NotFound(String),
    #[error("{source_name} names {path}, which does not exist")]
    Missing { source_name: String, path: PathBuf },
    #[error("cannot start ONNX Runtime from {path}: the library does not open: {source}")]
    Library {
        path: PathBuf,
        source: Arc<ort::LoadDynamicError>,
    },
    #[error("cannot start ONNX Runtime from {path}: {source}")]
    Load {
        path: PathBuf,
        source: Arc<ort::Error>,
    },
    #[error("cannot load model {path}: {}", source.as_ref().map_or("no such file".to_string(), |e| e.to_string()))]
    Model {
        path: PathBuf,
        /// `None`: the file does not exist.
        source: Option<Arc<ort::Error>>,
    },
    #[error("model {path}: {message}")]
    Contract { path: PathBuf, message: String },
    #[error("descriptor.execution_provider {provider}: {message}")]
    Provider {
        provider: ExecutionProvider,
        message: String,
    },
    #[error("inference failed on model {path}: {source}")]
    Run {
        path: PathBuf,
        source: Arc<ort::Error>,
    },
}

fn venv_library(venv: &Path) -> Option<PathBuf> {
    let lib = std::fs::read_dir(venv.join("lib")).ok()?;
    let mut candidates: Vec<PathBuf> = lib
        .flatten()
        .map(|py| py.path().join("site-packages/onnxruntime/capi"))
        .filter_map(|capi| std::fs::read_dir(capi).ok())
        .flat_map(|d| d.flatten().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so"))
        })
        .collect();
    // Prefer the fully versioned file name (libonnxruntime.so.1.x.y) that the wheel ships.
    candidates.sort_by_key(|p| std::cmp::Reverse(p.as_os_str().len()));
    candidates.into_iter().next()
}

/// Finds the ONNX Runtime library: `ORT_DYLIB_PATH`, then `params_path` (the parameter
/// `descriptor.ort_library`, empty for unset), then, in a source checkout, its virtualenv. An
/// install has no library of its own (the board decides which build fits, README).
pub fn locate(params_path: &str) -> Result<LocatedRuntime, OnnxError> {
    if let Some(p) = std::env::var_os(ORT_DYLIB_ENV).filter(|p| !p.is_empty()) {
        let path = PathBuf::from(p);
        if !path.exists() {
            return Err(OnnxError::Missing {
                source_name: RuntimeSource::EnvVar.to_string(),
                path,
            });
        }
        return Ok(LocatedRuntime {
            path,
            source: RuntimeSource::EnvVar,
        });
    }
    if !params_path.is_empty() {
        let path = PathBuf::from(params_path);
        if !path.exists() {
            return Err(OnnxError::Missing {
                source_name: RuntimeSource::Params.to_string(),
                path,
            });
        }
        return Ok(LocatedRuntime {
            path,
            source: RuntimeSource::Params,
        });
    }
    let venv = relocd_core::install::layout()
        .checkout
        .as_ref()
        .map(|c| c.join(PROJECT_VENV));
    venv.as_deref()
        .and_then(venv_library)
        .map(|path| LocatedRuntime {
            path,
            source: RuntimeSource::ProjectVenv,
        })
        .ok_or_else(|| {
            OnnxError::NotFound(match &venv {
                Some(v) => format!(
                    "${ORT_DYLIB_ENV} (unset), descriptor.ort_library (empty), {}/lib/python*/site-packages/onnxruntime/capi/libonnxruntime.so*",
                    v.display()
                ),
                None => format!(
                    "${ORT_DYLIB_ENV} (unset), descriptor.ort_library (empty); an installed relocd has no library of its own"
                ),
            })
        })
}

/// A started ONNX Runtime: `ort` loads the library once per process, so this is process-wide.
pub struct Runtime {
    pub env: ort::environment::Environment,
    pub located: LocatedRuntime,
}

static RUNTIME: OnceLock<Result<Runtime, OnnxError>> = OnceLock::new();

/// Loads ONNX Runtime (once per process) and returns it. Later calls return the first result,
/// whatever their argument, because a process can hold only one runtime library.
pub fn runtime(params_path: &str) -> Result<&'static Runtime, OnnxError> {
    RUNTIME
        .get_or_init(|| {
            let located = locate(params_path)?;
            let load_err = |e: ort::Error| OnnxError::Load {
                path: located.path.clone(),
                source: Arc::new(e),
            };
            let env = ort::init_from(&located.path)
                .map_err(|e| OnnxError::Library {
                    path: located.path.clone(),
                    source: Arc::new(e),
                })?
                .with_name("relocd")
                .build()
                .map_err(load_err)?;
            tracing::info!(
                path = %located.path.display(),
                source = %located.source,
                "ONNX Runtime loaded"
            );
            Ok(Runtime { env, located })
        })
        .as_ref()
        .map_err(Clone::clone)
}

/// The registration of a GPU provider, after checking that the library was built with it;
/// `None` for the CPU, which every session has.
fn gpu_provider(
    rt: &Runtime,
    provider: ExecutionProvider,
) -> Result<Option<ort::ep::ExecutionProviderDispatch>, OnnxError> {
    use ort::ep::ExecutionProvider as _;
    let (available, dispatch) = match provider {
        ExecutionProvider::Cpu => return Ok(None),
        ExecutionProvider::Cuda => (
            ort::ep::CUDA::is_available(),
            ort::ep::CUDA::default().build(),
        ),
        ExecutionProvider::Tensorrt => (
            ort::ep::TensorRT::is_available(),
            ort::ep::TensorRT::default().build(),
        ),
    };
    match available {
        Ok(true) => Ok(Some(dispatch)),
        Ok(false) => Err(OnnxError::Provider {
            provider,
            message: format!(
                "the ONNX Runtime library {} was not built with it (the PyPI wheel onnxruntime is CPU only: use onnxruntime-gpu, or NVIDIA's build on a Jetson)",
                rt.located.path.display()
            ),
        }),
        Err(e) => Err(OnnxError::Provider {
            provider,
            message: e.to_string(),
        }),
    }
}

/// A model with one f32 input and one f32 output, with their static shapes checked at load so a
/// wrong model fails at start-up rather than at the first frame.
pub struct OnnxModel {
    session: Session,
    path: PathBuf,
    input_name: String,
    output_name: String,
    /// Declared input shape; -1 marks a dynamic dimension.
    pub input_shape: Vec<i64>,
    /// Declared output shape; -1 marks a dynamic dimension.
    pub output_shape: Vec<i64>,
}

impl OnnxModel {
    /// Loads a model on `threads` intra-op threads of `provider`; a GPU provider that the
    /// library lacks, or that cannot start, is an error rather than a silent fall back to CPU.
    pub fn load(
        rt: &Runtime,
        path: &Path,
        threads: usize,
        provider: ExecutionProvider,
    ) -> Result<OnnxModel, OnnxError> {
        let model_err = |source: Option<ort::Error>| OnnxError::Model {
            path: path.to_path_buf(),
            source: source.map(Arc::new),
        };
        if !path.is_file() {
            return Err(model_err(None));
        }
        let mut builder = Session::builder(&rt.env)
            .map_err(|e| model_err(Some(e)))?
            .with_intra_threads(threads)
            .map_err(|e| model_err(Some(e.into())))?;
        if let Some(ep) = gpu_provider(rt, provider)? {
            builder = builder
                .with_execution_providers([ep.error_on_failure()])
                .map_err(|e| OnnxError::Provider {
                    provider,
                    message: e.to_string(),
                })?;
        }
        let session = builder
            .commit_from_file(path)
            .map_err(|e| model_err(Some(e)))?;
        let contract = |message: String| OnnxError::Contract {
            path: path.to_path_buf(),
            message,
        };
        let (inputs, outputs) = (session.inputs(), session.outputs());
        if inputs.len() != 1 || outputs.len() != 1 {
            return Err(contract(format!(
                "expected one input and one output, found {} and {}",
                inputs.len(),
                outputs.len()
            )));
        }
        let f32_shape = |o: &ort::value::Outlet, what: &str| -> Result<Vec<i64>, OnnxError> {
            match (o.dtype().tensor_type(), o.dtype().tensor_shape()) {
                (Some(ort::value::TensorElementType::Float32), Some(shape)) => {
                    Ok(shape.iter().copied().collect())
                }
                _ => Err(contract(format!(
                    "{what} '{}' must be a float32 tensor, found {:?}",
                    o.name(),
                    o.dtype()
                ))),
            }
        };
        let input_shape = f32_shape(&inputs[0], "input")?;
        let output_shape = f32_shape(&outputs[0], "output")?;
        let input_name = inputs[0].name().to_string();
        let output_name = outputs[0].name().to_string();
        Ok(OnnxModel {
            session,
            path: path.to_path_buf(),
            input_name,
            output_name,
            input_shape,
            output_shape,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn input_name(&self) -> &str {
        &self.input_name
    }

    pub fn output_name(&self) -> &str {
        &self.output_name
    }

    /// Runs the model on one input array and returns its output.
    pub fn run(&mut self, input: ArrayViewD<'_, f32>) -> Result<ArrayD<f32>, OnnxError> {
        let path = &self.path;
        let run_err = |e: ort::Error| OnnxError::Run {
            path: path.clone(),
            source: Arc::new(e),
        };
        let tensor = TensorRef::from_array_view(input).map_err(run_err)?;
        let outputs = self
            .session
            .run(ort::inputs![self.input_name.as_str() => tensor])
            .map_err(run_err)?;
        let out = outputs[0].try_extract_array::<f32>().map_err(run_err)?;
        Ok(out.to_owned())
    }
}
