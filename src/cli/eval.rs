//! `relocd eval`: evaluations that print accuracy figures.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_flight::place::descriptor::Descriptor;
use relocd_tools::eval::place as place_eval;
use relocd_tools::sitl::viewpoint;

use super::{load_params, machine, replay_options};

#[derive(Subcommand)]
pub enum EvalAction {
    /// CPU per second of flight in an already-mapped place (minute 2 of the mission on), with
    /// every keyframe stored (`map.admission: all`, relocd before #39) and with coverage
    /// admission, one deterministic replay after the other through the real daemon.
    Admission {
        /// Mission to fly (10 keyframes a second around one room).
        #[arg(default_value = "missions/circling.yaml")]
        mission: PathBuf,
        /// Folder for both runs' reports.
        #[arg(long, default_value = "build/eval/admission")]
        out: PathBuf,
        /// Where rendered sequences are cached (default: as `relocd sitl`).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// Folder of texture photographs (default: build/textures from ./setup.sh).
        #[arg(long)]
        textures: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Loop-pair relative pose vs ground truth, and false accepts over non-matching pairs.
    Relpose {
        /// Loop-closure fixture (poses.csv, left_img_i.png, ...) or EuRoC sequence (mav0/).
        #[arg(long)]
        pairs: PathBuf,
        /// A second ground truth in the IMU (body) frame, EuRoC state_groundtruth_estimate0
        /// data.csv, looked up by the frames' timestamps; errors are also reported against it.
        #[arg(long)]
        imu_truth: Option<PathBuf>,
        /// Parameters file (defaults otherwise).
        #[arg(long)]
        params: Option<PathBuf>,
        /// Print one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Recall@1/@5 and PR-AUC on a VPR-Bench folder (query/, ref/, ground_truth.csv).
    Vpr {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        params: Option<PathBuf>,
        /// Where the precision-recall PNG goes.
        #[arg(long, default_value = "build/eval/vpr_pr.png")]
        plot: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// A VPR-Bench folder replayed as one flight (ref traversal, then query traversal) through
    /// the loop detector with its consistency rule: candidates, precision and recall.
    VprFlight {
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long)]
        params: Option<PathBuf>,
        /// Override `place_recognition.exclude_recent` (keyframes): a VPR set has far fewer
        /// frames per metre than a VIO's keyframes, so the paper's 150 would hide the first pass.
        #[arg(long, default_value_t = VPR_FLIGHT_EXCLUDE_RECENT)]
        exclude_recent: u32,
        #[arg(long)]
        json: bool,
    },
    /// Kidnap recovery against the heading change of the revisit: rendered rooms, each flown
    /// with a first pass, a kidnap and a revisit at every angle, plus revisits of rooms never
    /// seen, all through the real daemon (`relocd sitl`).
    Viewpoint {
        /// Folder for the per-scenario replays, the plot and `viewpoint.json`.
        #[arg(long, default_value = "build/eval/viewpoint")]
        out: PathBuf,
        /// Rooms with a first pass; each is revisited at every angle.
        #[arg(long, default_value_t = 6)]
        rooms: u32,
        /// Revisits of rooms the first pass never saw.
        #[arg(long, default_value_t = 20)]
        negatives: u32,
        /// Heading changes of the revisit from the first pass, degrees.
        #[arg(long, value_delimiter = ',', default_value = "0,15,30,45,60")]
        angles: Vec<f64>,
        /// Seeds the rooms (seeds 1 to 10 were used while building and tuning the policy, see
        /// docs/viewpoint.md; seed 11 was held out for its figures).
        #[arg(long, default_value_t = 2)]
        seed: u64,
        /// Daemon parameters for every scenario (defaults otherwise).
        #[arg(long)]
        params: Option<PathBuf>,
        /// Where rendered parts are cached (default: as `relocd sitl`).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// Folder of texture photographs (default: build/textures from ./setup.sh).
        #[arg(long)]
        textures: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Loop-detection precision/recall (configured threshold, consistency rule) and PR-AUC on an
    /// EuRoC sequence with ground truth (mav0/cam0, mav0/state_groundtruth_estimate0).
    Loops {
        #[arg(long)]
        sequence: PathBuf,
        #[arg(long)]
        params: Option<PathBuf>,
        /// Where the precision-recall PNG goes.
        #[arg(long, default_value = "build/eval/loops_pr.png")]
        plot: PathBuf,
        /// Same place by ground truth: left-camera centres at most this far apart, metres.
        #[arg(long, default_value_t = place_eval::SAME_PLACE_MAX_DISTANCE_M)]
        max_distance_m: f64,
        /// Same place by ground truth: optical axes at most this angle apart, degrees.
        #[arg(long, default_value_t = place_eval::SAME_PLACE_MAX_ANGLE_DEG)]
        max_angle_deg: f64,
        #[arg(long)]
        json: bool,
    },
    /// Fleet negatives (docs/fleet.md): pairs of vehicles flying different rooms at once, linked
    /// over Zenoh, through the real daemons in lockstep; none may join the other's frame.
    FleetNegatives {
        /// Pairs to fly (each its own two rooms).
        #[arg(long, default_value_t = 10)]
        pairs: usize,
        #[arg(long, default_value = "build/eval/fleet_negatives")]
        out: PathBuf,
        /// Where rendered sequences are cached (default: as `relocd sitl`).
        #[arg(long)]
        cache: Option<PathBuf>,
        /// Folder of texture photographs (default: build/textures from ./setup.sh).
        #[arg(long)]
        textures: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

/// `eval vpr-flight`'s exclusion window: shorter than one traversal of the corridor set (111
/// images), so the second traversal can find the first.
const VPR_FLIGHT_EXCLUDE_RECENT: u32 = 30;

pub fn command(action: EvalAction) -> anyhow::Result<ExitCode> {
    match action {
        EvalAction::FleetNegatives {
            pairs,
            out,
            cache,
            textures,
            json,
        } => {
            let cache = cache.unwrap_or_else(|| relocd_core::install::layout().cache_dir.0.clone());
            let textures = textures.unwrap_or_else(relocd_tools::sitl::render::default_texture_dir);
            let options = replay_options(
                out,
                false,
                Default::default(),
                relocd_tools::sitl::harness::Autopilot::Standin,
            )?;
            let print = |l: &str| println!("{l}");
            let r =
                relocd_tools::sitl::fleet::negatives(pairs, &options, (&cache, &textures), &print)
                    .context("flying the fleet negatives")?;
            println!(
                "fleet negatives: {} pairs in different rooms, {} joins ({} peer keyframes taken, {} feature requests)",
                r.pairs, r.joins, r.peer_keyframes, r.feature_requests
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            return Ok(ExitCode::SUCCESS);
        }
        EvalAction::Admission {
            mission,
            out,
            cache,
            textures,
            json,
        } => {
            let m = relocd_core::mission::Mission::load(&mission).context("loading the mission")?;
            let cache = cache.unwrap_or_else(|| relocd_core::install::layout().cache_dir.0.clone());
            let textures = textures.unwrap_or_else(relocd_tools::sitl::render::default_texture_dir);
            let options = replay_options(
                out.clone(),
                false,
                Default::default(),
                relocd_tools::sitl::harness::Autopilot::Standin,
            )?;
            let r = relocd_tools::sitl::admission::compare_admission(
                &m,
                &options,
                (&cache, &textures),
                machine(),
                &mut |l| println!("{l}"),
            )
            .context("flying the mission twice")?;
            for run in [&r.before, &r.after] {
                let stages: Vec<String> = run
                    .mapped_stage_cpu_per_flight_s
                    .iter()
                    .map(|(k, v)| format!("{k} {v:.3}"))
                    .collect();
                println!(
                    "admission {}: {} keyframes stored, growth minute 2 to 10 {}, {} loops, output ATE {} m; CPU per second of flight from minute 2: {} s ({})",
                    run.admission,
                    run.keyframes_stored,
                    run.map_growth_2_to_10_min
                        .map_or("-".to_string(), |g| format!("{g:.3}")),
                    run.loops_accepted,
                    run.ate_output_m
                        .map_or("-".to_string(), |a| format!("{a:.3}")),
                    run.mapped_cpu_per_flight_s
                        .map_or("-".to_string(), |c| format!("{c:.3}")),
                    stages.join(", ")
                );
            }
            println!(
                "mapped-place CPU, coverage over all: {} ({})",
                r.mapped_cpu_ratio
                    .map_or("-".to_string(), |x| format!("{x:.2}")),
                r.machine
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            return Ok(ExitCode::SUCCESS);
        }
        EvalAction::Viewpoint {
            out,
            rooms,
            negatives,
            angles,
            seed,
            params,
            cache,
            textures,
            json,
        } => {
            let spec = viewpoint::SweepSpec {
                rooms,
                negatives,
                angles_deg: angles,
                seed,
            };
            return sweep(&spec, &out, &params, &cache, textures, json);
        }
        EvalAction::VprFlight {
            dataset,
            params,
            exclude_recent,
            json,
        } => {
            let p = load_params(&params)?;
            let mut d = Descriptor::load(&p.descriptor).context("loading the descriptor model")?;
            let mut pr = p.place_recognition.clone();
            pr.exclude_recent = exclude_recent;
            let r = place_eval::eval_vpr_flight(&mut d, &dataset, &pr)
                .with_context(|| format!("replaying {} as a flight", dataset.display()))?;
            println!(
                "vpr flight {}: {} keyframes, {} revisits; {} candidates ({} correct): precision {:.3}, recall {:.3} (threshold {}, {} consistent queries, latest {} excluded)",
                dataset.display(),
                r.keyframes,
                r.revisits,
                r.candidates,
                r.correct,
                r.precision,
                r.recall,
                r.threshold,
                r.consistent_queries,
                r.exclude_recent
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            return Ok(ExitCode::SUCCESS);
        }
        EvalAction::Relpose {
            pairs,
            imu_truth,
            params,
            json,
        } => return relpose(&pairs, imu_truth.as_deref(), &params, json),
        EvalAction::Vpr {
            dataset,
            params,
            plot,
            json,
        } => {
            let p = load_params(&params)?.descriptor;
            let mut d = Descriptor::load(&p).context("loading the descriptor model")?;
            let r = place_eval::eval_vpr(&mut d, &dataset)
                .with_context(|| format!("evaluating on {}", dataset.display()))?;
            let title = format!(
                "{} {}x{}: R@1 {:.3} R@5 {:.3} PR-AUC {:.3}",
                dataset
                    .file_name()
                    .map(|n| n.to_string_lossy())
                    .unwrap_or_default(),
                p.input_width,
                p.input_height,
                r.recall_at_1,
                r.recall_at_5,
                r.pr_auc
            );
            place_eval::plot_pr_curve(&r.pr_curve, &title, &plot).context("writing the PR plot")?;
            println!(
                "{title} over {} queries; PR curve: {}",
                r.queries,
                plot.display()
            );
            println!(
                "with the references as a fleet peer gets them (f16): R@1 {:.3} R@5 {:.3}",
                r.recall_at_1_f16_refs, r.recall_at_5_f16_refs
            );
            if json {
                println!(
                    "{}",
                    serde_json::json!({"queries": r.queries, "recall_at_1": r.recall_at_1,
                        "recall_at_5": r.recall_at_5, "pr_auc": r.pr_auc,
                        "recall_at_1_f16_refs": r.recall_at_1_f16_refs,
                        "recall_at_5_f16_refs": r.recall_at_5_f16_refs})
                );
            }
        }
        EvalAction::Loops {
            sequence,
            params,
            plot,
            max_distance_m,
            max_angle_deg,
            json,
        } => {
            let same = place_eval::SamePlace {
                max_distance_m,
                max_angle_deg,
            };
            return loops(&sequence, &params, &plot, same, json);
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The viewpoint sweep: its table, plot and JSON.
fn sweep(
    spec: &viewpoint::SweepSpec,
    out: &std::path::Path,
    params_file: &Option<PathBuf>,
    cache: &Option<PathBuf>,
    textures: Option<PathBuf>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    let p = load_params(params_file)?;
    let overrides = match params_file {
        Some(f) => {
            // Already checked (size, nesting, values) by load_params above.
            let text = relocd_core::util::text_file::read_text(
                f,
                relocd_core::util::text_file::CONFIG_MAX_BYTES,
            )
            .with_context(|| format!("reading {}", f.display()))?;
            Some(
                serde_norway::from_str::<serde_norway::Value>(&text)
                    .with_context(|| format!("parsing {}", f.display()))?,
            )
        }
        None => None,
    };
    let mut d = Descriptor::load(&p.descriptor).context("loading the descriptor model")?;
    let options = viewpoint::SweepOptions {
        out: out.to_path_buf(),
        cache: cache
            .clone()
            .unwrap_or_else(|| relocd_core::install::layout().cache_dir.0.clone()),
        textures: textures.unwrap_or_else(relocd_tools::sitl::render::default_texture_dir),
        // Many short scenarios: the stand-in, and as fast as the daemon goes.
        replay: replay_options(
            out.to_path_buf(),
            false,
            Default::default(),
            relocd_tools::sitl::harness::Autopilot::Standin,
        )?,
        params: overrides,
    };
    let started = std::time::Instant::now();
    let r = viewpoint::run_sweep(spec, &options, &mut d, &mut |l| println!("{l}"))
        .context("running the viewpoint sweep")?;
    for line in viewpoint::table_lines(&r) {
        println!("{line}");
    }
    let plot = out.join("viewpoint.png");
    let title = format!(
        "viewpoint sweep: {} rooms, {} negatives (seed {})",
        spec.rooms, spec.negatives, spec.seed
    );
    viewpoint::plot_sweep(&r, &title, &plot).context("writing the sweep plot")?;
    let text = serde_json::to_string(&r)?;
    std::fs::write(out.join("viewpoint.json"), &text)
        .with_context(|| format!("writing {}", out.join("viewpoint.json").display()))?;
    println!(
        "{} scenarios in {:.0} s on {}; plot {}",
        r.scenarios.len(),
        started.elapsed().as_secs_f64(),
        machine(),
        plot.display()
    );
    if json {
        println!("{text}");
    }
    Ok(ExitCode::SUCCESS)
}

/// Loop detection over a sequence against its ground truth, with the PR plot.
fn loops(
    sequence: &std::path::Path,
    params: &Option<PathBuf>,
    plot: &std::path::Path,
    same: place_eval::SamePlace,
    json: bool,
) -> anyhow::Result<ExitCode> {
    let p = load_params(params)?;
    let mut d = Descriptor::load(&p.descriptor).context("loading the descriptor model")?;
    let r = place_eval::eval_loops(&mut d, sequence, &p.place_recognition, same, &mut |line| {
        println!("{line}")
    })
    .with_context(|| format!("evaluating loops on {}", sequence.display()))?;
    let pr = &p.place_recognition;
    let precision = r
        .precision
        .map_or_else(|| "n/a (no candidate)".to_string(), |v| format!("{v:.3}"));
    println!(
        "{} frames, {:.1} ms per frame (PNG read + {}x{} descriptor); {} queries with a revisit, {} same-place pairs",
        r.frames,
        r.ms_per_frame,
        p.descriptor.input_width,
        p.descriptor.input_height,
        r.queries_with_revisit,
        r.same_place_pairs
    );
    println!(
        "threshold {} with {} consistent queries: precision {precision} ({} of {} candidates correct), recall {:.3}",
        pr.threshold, pr.consistent_queries, r.correct_candidates, r.candidates, r.recall
    );
    let title = format!(
        "{}: best-match PR-AUC {:.3} (threshold swept)",
        sequence
            .file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default(),
        r.pr_auc
    );
    place_eval::plot_pr_curve(&r.pr_curve, &title, plot).context("writing the PR plot")?;
    println!(
        "PR-AUC {:.3} (best match per query, threshold swept, no consistency rule); PR curve: {}",
        r.pr_auc,
        plot.display()
    );
    if json {
        println!(
            "{}",
            serde_json::json!({"precision": r.precision, "recall": r.recall, "pr_auc": r.pr_auc})
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// Loop-pair geometry against ground truth, and false accepts over the non-matching pairs.
fn relpose(
    dir: &std::path::Path,
    imu_truth: Option<&std::path::Path>,
    params: &Option<PathBuf>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use relocd_tools::eval::relpose;
    let params = load_params(params)?;
    let mut set = relpose::load_pairs(dir)
        .with_context(|| format!("loading pairs from {}", dir.display()))?;
    if let Some(file) = imu_truth {
        let traj = relpose::load_euroc_ground_truth(file)
            .with_context(|| format!("loading {}", file.display()))?;
        set.add_imu_truth(&traj);
    }
    let report = relpose::evaluate(&set, &params.geometry).context("evaluating relative poses")?;
    for r in &report.results {
        let c = r.verdict.counts();
        let outcome = match (&r.verdict, r.errors()) {
            (_, Some(e)) => format!(
                "accepted  PnP {:.1} cm {:.2} deg | 3-D-3-D {:.1} cm {:.2} deg",
                e[0] * 100.0,
                e[1],
                e[2] * 100.0,
                e[3]
            ),
            (relocd_flight::geometry::LoopVerdict::Rejected { reason, .. }, None) => {
                format!("rejected ({reason:?})")
            }
            _ => String::new(),
        };
        println!(
            "{} {:>22} -> {:<22} gms {:>4} pnp {:>4} icp {:>4} {:>6.1} ms  {outcome}",
            if r.positive { "pos" } else { "neg" },
            r.a,
            r.b,
            c.gms_inliers,
            c.pnp_inliers,
            c.icp_inliers,
            r.match_ms
        );
        if let Some(e) = r.imu_errors() {
            println!(
                "    vs IMU-frame truth: PnP {:.1} cm {:.2} deg | 3-D-3-D {:.1} cm {:.2} deg",
                e[0] * 100.0,
                e[1],
                e[2] * 100.0,
                e[3]
            );
        }
    }
    let (mt, mr) = report.max_errors();
    println!(
        "positives {} (rejected {}), max error {:.1} cm / {:.2} deg; negatives {}, false accepts {}; features {:.1} ms per keyframe",
        report.positives().count(),
        report.rejected_positives(),
        mt * 100.0,
        mr,
        report.negatives(),
        report.false_accepts(),
        report.features_ms
    );
    if json {
        println!("{}", report.to_json());
    }
    Ok(ExitCode::SUCCESS)
}
