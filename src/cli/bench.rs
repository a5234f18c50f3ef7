//! `relocd bench`: benchmarks that print their figures (with --json, one JSON object last).

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Subcommand;
use relocd_core::mission::Mission;
use relocd_core::params::Params;
use relocd_tools::bench::place as place_bench;

use super::{load_params, machine};

/// The arguments of the benchmarks timed on the real EuRoC loop pairs.
#[derive(clap::Args)]
pub struct PairBenchArgs {
    /// Pairs to time (default: $RELOCD_SHARED_DATA or ../shared/data, euroc/lcd_pairs).
    #[arg(long)]
    pairs: Option<PathBuf>,
    #[arg(long, default_value_t = 20)]
    rounds: u32,
    #[arg(long)]
    params: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
pub enum BenchAction {
    /// Pose graph update time on a scripted multi-world run (one loop added, graph re-solved).
    Graph {
        #[arg(long, default_value_t = 50)]
        worlds: usize,
        #[arg(long, default_value_t = 20_000)]
        keyframes: usize,
        /// Loops in the graph before the timed updates.
        #[arg(long, default_value_t = 400)]
        loops: usize,
        #[arg(long, default_value_t = 50)]
        updates: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Parameters file (pose_graph section used); defaults otherwise.
        #[arg(long)]
        params: Option<PathBuf>,
        /// Print one JSON object as the last line.
        #[arg(long)]
        json: bool,
    },
    /// Milliseconds per loop pair from raw 752x480 stereo images, one thread, per stage.
    Relpose(PairBenchArgs),
    /// ms per keyframe on one thread, end to end in the image stages: descriptor, ORB and
    /// stereo features, one loop candidate's check (real EuRoC stereo pairs).
    Keyframe(PairBenchArgs),
    /// ms per frame (one thread) of the 512-D, 1536-D and VGG16-shaped networks.
    Descriptor {
        /// Folder holding the built networks (default: build/models in a checkout).
        #[arg(long)]
        models: Option<PathBuf>,
        #[arg(long, default_value_t = 20)]
        iterations: usize,
        #[arg(long)]
        json: bool,
    },
    /// ms per query of the descriptor index (4,000 rows exact; 1,000,000 rows approximate) with
    /// recall against exact search, and the machine's read bandwidth.
    Index {
        /// Rows of the large map (the JSON keys keep their `_1m` names).
        #[arg(long, default_value_t = 1_000_000)]
        large_rows: usize,
        #[arg(long, default_value_t = 100)]
        queries: usize,
        #[arg(long)]
        json: bool,
    },
    /// Latency that `relocd bridge ros2` adds to the pose path: ROS 2 odometry written on DDS
    /// (loopback) to its VIO sample on iceoryx2, with stereo images beside it.
    Bridge {
        #[arg(long, default_value_t = 2000)]
        samples: usize,
        #[arg(long, default_value_t = 200.0)]
        rate_hz: f64,
        /// A stereo pair with every n-th sample (0: none).
        #[arg(long, default_value_t = 10)]
        image_every: usize,
        #[arg(long, default_value_t = 752)]
        width: u32,
        #[arg(long, default_value_t = 480)]
        height: u32,
        /// `ipc.pose_priority` of the bridge and of the receiver that stands for the daemon:
        /// SCHED_FIFO at this priority (needs CAP_SYS_NICE); 0: ordinary scheduling.
        #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u32).range(0..=99))]
        pose_priority: u32,
        #[arg(long)]
        json: bool,
    },
    /// Latency from a VIO sample over iceoryx2 to its MAVLink pose on a UDP peer (loopback).
    Io {
        #[arg(long, default_value_t = 2000)]
        samples: usize,
        #[arg(long, default_value_t = 100.0)]
        rate_hz: f64,
        /// A EuRoC `mav0` folder (calibration and stereo frames): its frames are published as
        /// keyframes beside the samples, so the image stages run while the latency is timed.
        #[arg(long)]
        keyframes: Option<PathBuf>,
        /// A keyframe with every n-th sample.
        #[arg(long, default_value_t = 20)]
        keyframe_every: usize,
        /// With --keyframes: alternate runs without and with a map file (a new one each run)
        /// and report what writing the map adds to the latency.
        #[arg(long)]
        map: bool,
        /// Pairs of runs (without, with the map) for --map.
        #[arg(long, default_value_t = 2)]
        rounds: usize,
        #[arg(long)]
        json: bool,
    },
    /// Map file: write a large one, then load it as the daemon does at start-up.
    Map {
        #[arg(long, default_value_t = 20_000)]
        keyframes: usize,
        /// Stored features per keyframe (geometry.orb_features caps it; 1000 by default).
        #[arg(long, default_value_t = 1000)]
        features: usize,
        /// Folder for the map file (default: a temporary one, removed afterwards).
        #[arg(long)]
        dir: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
    /// Resident memory of the keyframe stores (descriptors, features, graph) after a long flight.
    Memory {
        #[arg(long, default_value_t = 20_000)]
        keyframes: usize,
        /// Stored features per keyframe (geometry.orb_features caps it; 1000 by default).
        #[arg(long, default_value_t = 1000)]
        features: usize,
        #[arg(long)]
        json: bool,
    },
    /// Synthetic rendering speed: stereo frames per second, PNGs written, all cores.
    Render {
        #[arg(long, default_value = "missions/default.yaml")]
        mission: PathBuf,
        /// Seconds of the mission to render.
        #[arg(long, default_value_t = 5.0)]
        seconds: f64,
        #[arg(long)]
        json: bool,
    },
}

pub fn command(action: BenchAction) -> anyhow::Result<ExitCode> {
    println!(
        "machine: {}; 1-minute load average {} at start",
        machine(),
        load_average()
    );
    let mut print = |line: &str| println!("{line}");
    let (figures, json) = match action {
        BenchAction::Graph {
            worlds,
            keyframes,
            loops,
            updates,
            seed,
            params,
            json,
        } => {
            let params = load_params(&params)?;
            let config = relocd_tools::bench::graph::GraphBenchConfig {
                worlds,
                keyframes,
                initial_loops: loops,
                updates,
                seed,
            };
            let r = relocd_tools::bench::graph::bench_graph(params.pose_graph, &config)
                .context("pose graph benchmark")?;
            println!(
                "pose graph ({}): {} worlds ({} joined to w0), {} keyframes, {} loops; reduced graph {} nodes, {} factors",
                r.dof,
                r.worlds,
                r.worlds_in_reference_set,
                r.keyframes,
                r.loops,
                r.graph_nodes,
                r.graph_factors
            );
            println!(
                "first solve {:.1} ms; per update over {}: median {:.2} ms, p90 {:.2} ms, max {:.2} ms, median {} iterations",
                r.ms_first_solve,
                r.updates,
                r.ms_per_update_median,
                r.ms_per_update_p90,
                r.ms_per_update_max,
                r.iterations_median
            );
            (serde_json::to_value(&r)?, json)
        }
        BenchAction::Relpose(PairBenchArgs {
            pairs,
            rounds,
            params,
            json,
        }) => return relpose(pairs, rounds, &params, json),
        BenchAction::Keyframe(PairBenchArgs {
            pairs,
            rounds,
            params,
            json,
        }) => {
            use relocd_tools::eval::relpose;
            let mut params = load_params(&params)?;
            params.descriptor.threads = 1;
            let dir = pairs.unwrap_or_else(relpose::default_pairs_dir);
            relocd_flight::geometry::single_threaded_opencv()?;
            let set = relpose::load_pairs(&dir)
                .with_context(|| format!("loading pairs from {}", dir.display()))?;
            let mut descriptor =
                relocd_flight::place::descriptor::Descriptor::load(&params.descriptor)
                    .context("loading the descriptor model (descriptor.model_path)")?;
            let r = relocd_tools::bench::relpose::bench_keyframe(
                &set,
                &params.geometry,
                &mut descriptor,
                rounds,
            )
            .context("timing keyframes")?;
            print(&format!(
                "bench keyframe: {} keyframes at {}x{}, 1 thread: {:.2} ms per keyframe = descriptor {:.2} + features {:.2} + one check {:.2}{}",
                r.keyframes,
                r.width_px,
                r.height_px,
                r.ms_per_keyframe,
                r.descriptor_ms,
                r.features_ms,
                r.check_ms,
                r.cpu_ms_per_keyframe
                    .map(|c| format!(" ({c:.2} ms on the CPU)"))
                    .unwrap_or_default()
            ));
            print(&format!(
                "  library kernels alone: {:.2} ms = ONNX Runtime network {:.2} + OpenCV rectify {:.2} + pyramid {:.2} + FAST {:.2} + blur {:.2}",
                r.library_kernels_ms,
                r.network_ms,
                r.kernels.rectify_ms,
                r.kernels.pyramid_ms,
                r.kernels.fast_ms,
                r.kernels.blur_ms
            ));
            (serde_json::to_value(&r)?, json)
        }
        BenchAction::Descriptor {
            models,
            iterations,
            json,
        } => {
            let ort_library = Params::default().descriptor.ort_library;
            let figures = place_bench::bench_descriptor(
                &models.unwrap_or_else(|| relocd_core::install::layout().models_dir.0.clone()),
                &ort_library,
                iterations,
                &mut print,
            )
            .context("benchmarking the descriptor networks (built by `relocd model build`)")?;
            (figures, json)
        }
        BenchAction::Index {
            large_rows,
            queries,
            json,
        } => {
            let shortlist = Params::default().place_recognition.approx_shortlist as usize;
            let figures = place_bench::bench_index(large_rows, queries, shortlist, &mut print)
                .context("benchmarking the descriptor index")?;
            (figures, json)
        }
        BenchAction::Bridge {
            samples,
            rate_hz,
            image_every,
            width,
            height,
            pose_priority,
            json,
        } => {
            let r = relocd_tools::bench::bridge::run(
                samples,
                rate_hz,
                image_every,
                (width, height),
                pose_priority,
            )
            .context("bench bridge")?;
            print(&format!(
                "bench bridge: {} odometry samples at {:.0} Hz, {} of them received; {} stereo pairs of {}x{} mono8, {} keyframes; pose path priority {}; added latency (DDS write to iceoryx2 receive) p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; the bridge's own share (DDS receipt to iceoryx2 send) p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
                r.samples_sent,
                r.rate_hz,
                r.samples_received,
                r.image_pairs_sent,
                r.image_width,
                r.image_height,
                r.keyframes_received,
                match r.pose_priority {
                    0 => "ordinary".to_string(),
                    n => format!("SCHED_FIFO {n}"),
                },
                r.latency_ms_p50,
                r.latency_ms_p99,
                r.latency_ms_max,
                r.bridge_ms_p50,
                r.bridge_ms_p99,
                r.bridge_ms_max
            ));
            (serde_json::to_value(&r)?, json)
        }
        BenchAction::Io {
            samples,
            rate_hz,
            keyframes,
            keyframe_every,
            map,
            rounds,
            json,
        } => {
            use relocd_tools::bench::io::{IoLatency, KeyframeLoad};
            let line = |what: &str, r: &IoLatency| {
                format!(
                    "bench io{what}: {} samples at {:.1} Hz, {} keyframes, {} poses matched; latency p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms{}",
                    r.samples_sent,
                    r.rate_hz,
                    r.keyframes_sent,
                    r.poses_matched,
                    r.latency_ms_p50,
                    r.latency_ms_p99,
                    r.latency_ms_max,
                    r.map_keyframes_written
                        .map(|n| format!(", {n} keyframes written to the map"))
                        .unwrap_or_default()
                )
            };
            match (keyframes, map) {
                (None, true) => anyhow::bail!("bench io --map needs --keyframes MAV0"),
                (None, false) => {
                    let r =
                        relocd_tools::bench::io::run(samples, rate_hz, None).context("bench io")?;
                    print(&line("", &r));
                    (serde_json::to_value(&r)?, json)
                }
                (Some(mav0), false) => {
                    let load = KeyframeLoad {
                        mav0,
                        every: keyframe_every,
                        map: None,
                    };
                    let r = relocd_tools::bench::io::run(samples, rate_hz, Some(&load))
                        .context("bench io")?;
                    print(&line(" (image stages)", &r));
                    (serde_json::to_value(&r)?, json)
                }
                (Some(mav0), true) => {
                    let dir = tempfile::tempdir().context("a folder for the map files")?;
                    let (mut without, mut with) = (Vec::new(), Vec::new());
                    for round in 0..rounds.max(1) {
                        for on in [false, true] {
                            let load = KeyframeLoad {
                                mav0: mav0.clone(),
                                every: keyframe_every,
                                map: on.then(|| dir.path().join(format!("map-{round}.relocd"))),
                            };
                            let r = relocd_tools::bench::io::run(samples, rate_hz, Some(&load))
                                .context("bench io")?;
                            print(&line(if on { " (map on)" } else { " (map off)" }, &r));
                            if on { with.push(r) } else { without.push(r) }
                        }
                    }
                    let mean = |v: &[IoLatency]| {
                        v.iter().map(|r| r.latency_ms_p99).sum::<f64>() / v.len() as f64
                    };
                    let added = mean(&with) - mean(&without);
                    print(&format!(
                        "bench io: writing the map adds {added:.3} ms to the p99 latency (mean p99 {:.3} ms with the map, {:.3} ms without, {} rounds)",
                        mean(&with),
                        mean(&without),
                        with.len()
                    ));
                    (
                        serde_json::json!({
                            "map_added_ms_p99": added,
                            "with_map": with,
                            "without_map": without,
                        }),
                        json,
                    )
                }
            }
        }
        BenchAction::Map {
            keyframes,
            features,
            dir,
            json,
        } => {
            let tmp = tempfile::tempdir().context("a folder for the map file")?;
            let dir = dir.unwrap_or_else(|| tmp.path().to_path_buf());
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            let r = relocd_tools::bench::map::bench_map(&dir, keyframes, features, &mut print)
                .context("bench map")?;
            print(&format!(
                "bench map: {} keyframes of {} features: written in {:.1} s ({} per transaction), {:.1} KB per keyframe on disk; loaded in {:.2} s (read and checked {:.2} s, handed to detector and graph {:.2} s)",
                r.keyframes,
                r.features_per_keyframe,
                r.write_s,
                r.batch,
                r.bytes_per_keyframe / 1024.0,
                r.load_s,
                r.read_s,
                r.handover_s
            ));
            (serde_json::to_value(&r)?, json)
        }
        BenchAction::Memory {
            keyframes,
            features,
            json,
        } => {
            let params = Params::default();
            let r = relocd_tools::bench::memory::bench_memory(&params, keyframes, features, 512)
                .context("filling the keyframe stores")?;
            print(&format!(
                "bench memory: {} keyframes with {} features and a 512-D descriptor: {:.0} bytes per keyframe held; resident {:.0} MB before, {:.0} MB after, peak {:.0} MB",
                r.keyframes,
                r.features_per_keyframe,
                r.bytes_per_keyframe,
                r.rss_before_mb,
                r.rss_after_mb,
                r.peak_rss_mb
            ));
            (serde_json::to_value(&r)?, json)
        }
        BenchAction::Render {
            mission,
            seconds,
            json,
        } => {
            let m = Mission::load(&mission).with_context(|| "loading the mission")?;
            let frames = (seconds * m.camera_rate_hz).round() as usize;
            let out = tempfile::tempdir().context("temporary output folder")?;
            let textures = relocd_tools::sitl::render::default_texture_dir();
            let r = relocd_tools::sitl::render::render_sequence(
                &m,
                &textures,
                out.path(),
                Some(frames),
            )
            .context("rendering")?;
            print(&format!(
                "bench render: {} stereo frames 752x480 in {:.2} s: {:.1} frames/s on {} threads; 1-minute load average {} at the end",
                r.frames,
                r.seconds,
                r.frames_per_second,
                rayon::current_num_threads(),
                load_average(),
            ));
            if let Some(cpu) = r.cpu_seconds_per_frame {
                print(&format!(
                    "  CPU time {:.1} ms per stereo frame (user + system, all threads; set-up and PNG writing included)",
                    cpu * 1e3
                ));
            }
            (serde_json::to_value(&r)?, json)
        }
    };
    if json {
        println!("{figures}");
    }
    Ok(ExitCode::SUCCESS)
}

/// The 1-minute load average, printed with timings: on a shared machine it explains slow runs.
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "unknown".to_string())
}

/// Per-stage times of the loop-pair geometry, one thread.
fn relpose(
    dir: Option<PathBuf>,
    rounds: u32,
    params: &Option<PathBuf>,
    json: bool,
) -> anyhow::Result<ExitCode> {
    use relocd_tools::eval::relpose;
    let params = load_params(params)?;
    let dir = dir.unwrap_or_else(relpose::default_pairs_dir);
    relocd_flight::geometry::single_threaded_opencv()?;
    let set = relpose::load_pairs(&dir)
        .with_context(|| format!("loading pairs from {}", dir.display()))?;
    let report = relocd_tools::bench::relpose::bench_relpose(&set, &params.geometry, rounds)
        .context("timing relative poses")?;
    let t = &report.per_pair;
    let size = set
        .frames
        .first()
        .map(|f| (f.width, f.height))
        .unwrap_or_default();
    let stages = [
        ("rectify", t.rectify_ms),
        ("orb", t.orb_ms),
        ("stereo", t.stereo_ms),
        ("match", t.match_ms),
        ("gms", t.gms_ms),
        ("pnp", t.pnp_ms),
        ("icp", t.icp_ms),
    ];
    println!(
        "{} pairs at {}x{}, 1 thread: {:.2} ms per pair = one keyframe's features {:.2} ms (the candidate's are stored) + check {:.2} ms",
        report.pairs,
        size.0,
        size.1,
        t.total_ms(),
        report.keyframe_ms,
        report.check_ms
    );
    for (name, ms) in stages {
        println!("  {name:<8} {ms:>7.2} ms");
    }
    println!(
        "  both keyframes from raw images + check: {:.2} ms",
        report.raw_pair_ms
    );
    if let Some(cpu) = report.cpu_ms_per_pair {
        println!(
            "  on-CPU time {cpu:.2} ms per pair (excludes waiting for a core on a loaded machine)"
        );
    }
    if json {
        let mut o = serde_json::json!({
            "ms_per_pair": t.total_ms(),
            "ms_keyframe_features": report.keyframe_ms,
            "ms_pair_check": report.check_ms,
            "ms_per_pair_both_raw": report.raw_pair_ms,
            "pairs": report.pairs,
            "width": size.0,
            "height": size.1,
            "threads": 1,
            "cpu_ms_per_pair": report.cpu_ms_per_pair,
        });
        for (name, ms) in stages {
            o[format!("ms_{name}")] = ms.into();
        }
        println!("{o}");
    }
    Ok(ExitCode::SUCCESS)
}
