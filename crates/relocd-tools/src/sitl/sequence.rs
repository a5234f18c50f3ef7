//! The sequence a mission replays: a recorded EuRoC one, or one rendered once and cached (a
//! folder appears complete or not at all, whatever renders run beside it), paired with ground
//! truth, and the mission's VIO poses at its frames.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use nalgebra::Isometry3;

use super::error::{SitlError, io};
use super::render;
use super::vio_sim::{self, VioPose, VioSource};
use crate::dataset::AslReader;
use relocd_core::mission::Mission;
use relocd_core::trajectory::{self, StampedPose};

/// Bumped whenever the renderer's output changes, so cached sequences are rendered again.
const RENDER_CACHE_VERSION: u32 = 1;

/// FNV-1a: a stable hash of the text that defines a rendered sequence, for the cache name.
fn fnv1a(text: &str) -> u64 {
    text.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One stereo frame of the sequence with the rig's true pose.
#[derive(Clone, Debug)]
pub struct Frame {
    pub t_ns: i64,
    pub left: PathBuf,
    pub right: PathBuf,
    /// IMU body in the room (rendered) or the Vicon/Leica frame (EuRoC).
    pub truth_imu: Isometry3<f64>,
}

/// The sequence a mission replays.
pub struct Sequence {
    /// Folder holding `mav0/`.
    pub root: PathBuf,
    pub frames: Vec<Frame>,
    /// Whether it was rendered just now (false: found in the cache, or recorded).
    pub rendered_now: bool,
}

/// Finds (or renders into `cache`) the mission's sequence and pairs its frames with ground
/// truth. Frames outside the ground truth are left out.
pub fn prepare_sequence(
    mission: &Mission,
    cache: &Path,
    textures: &Path,
) -> Result<Sequence, SitlError> {
    let (root, rendered_now) = match &mission.dataset {
        Some(d) => {
            let root = if d.file_name().is_some_and(|n| n == "mav0") {
                d.parent().unwrap_or(Path::new(".")).to_path_buf()
            } else {
                d.clone()
            };
            (root, false)
        }
        None => {
            let key = format!(
                "{RENDER_CACHE_VERSION} {:?} {:?} {:?} {}",
                mission.scene, mission.trajectory, mission.render, mission.camera_rate_hz
            );
            let root = cache.join(format!("{}-{:016x}", mission.name, fnv1a(&key)));
            let complete = |root: &Path| root.join("mav0/cam1/data.csv").is_file();
            let fresh = !complete(&root);
            if fresh {
                // Rendered into a folder of its own, then renamed into place in one step: a
                // cached sequence is complete or absent, whatever other renders run beside it.
                static PARTS: AtomicU64 = AtomicU64::new(0);
                let partial = cache.join(format!(
                    ".partial-{}-{}",
                    std::process::id(),
                    PARTS.fetch_add(1, Ordering::Relaxed)
                ));
                let _ = std::fs::remove_dir_all(&partial);
                tracing::info!(mission = %mission.name, into = %root.display(), "rendering the sequence (cached for later runs)");
                render::render_sequence(mission, textures, &partial, None)?;
                if root.is_dir() && !complete(&root) {
                    // Left by a render that was killed before this scheme.
                    let _ = std::fs::remove_dir_all(&root);
                }
                if let Err(e) = std::fs::rename(&partial, &root) {
                    // Another render of the same sequence got there first; it is identical.
                    if !complete(&root) {
                        return Err(io("moving the render to", &root)(e));
                    }
                    let _ = std::fs::remove_dir_all(&partial);
                }
            }
            (root, fresh)
        }
    };
    let reader = AslReader::open(&root)?;
    let left = reader.camera_frames(0)?;
    let right = reader.camera_frames(1)?;
    let truth = reader.groundtruth()?;
    let mut frames = Vec::with_capacity(left.len());
    let mut j = 0;
    for l in left {
        while j < right.len() && right[j].t_ns < l.t_ns {
            j += 1;
        }
        let Some(r) = right.get(j).filter(|r| r.t_ns == l.t_ns) else {
            continue;
        };
        if let Some(truth_imu) = truth.at(l.t_ns) {
            frames.push(Frame {
                t_ns: l.t_ns,
                left: l.image,
                right: r.image.clone(),
                truth_imu,
            });
        }
    }
    if frames.len() < 2 {
        return Err(SitlError::Setup(format!(
            "{}: fewer than two stereo frames with ground truth",
            root.display()
        )));
    }
    Ok(Sequence {
        root,
        frames,
        rendered_now,
    })
}

/// The VIO poses of the mission at every frame.
pub fn vio_poses(mission: &Mission, seq: &Sequence) -> Result<Vec<VioPose>, SitlError> {
    let t0 = seq.frames[0].t_ns;
    match &mission.vio.recorded {
        None => {
            let truth: Vec<StampedPose> = seq
                .frames
                .iter()
                .map(|f| StampedPose {
                    t_ns: f.t_ns,
                    world_from_body: f.truth_imu,
                })
                .collect();
            Ok(vio_sim::simulate(
                VioSource::Simulated { truth: &truth },
                &mission.vio,
                &mission.kidnaps,
                t0,
            ))
        }
        Some(file) => {
            let recorded = crate::dataset::GroundTruth {
                poses: trajectory::read_tum(file)?,
            };
            let estimate: Vec<StampedPose> = seq
                .frames
                .iter()
                .map(|f| {
                    recorded
                        .at(f.t_ns)
                        .map(|p| StampedPose {
                            t_ns: f.t_ns,
                            world_from_body: p,
                        })
                        .ok_or_else(|| {
                            SitlError::Setup(format!(
                                "{}: no recorded VIO pose at t = {} ns (the estimate must cover every frame of the sequence)",
                                file.display(),
                                f.t_ns
                            ))
                        })
                })
                .collect::<Result<_, _>>()?;
            Ok(vio_sim::simulate(
                VioSource::Recorded {
                    estimate: &estimate,
                },
                &mission.vio,
                &mission.kidnaps,
                t0,
            ))
        }
    }
}
