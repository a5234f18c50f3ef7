//! `relocd sitl`: software-in-the-loop replay through the real daemon, and rendering.
//!
//! Progress goes to stderr and the results to stdout (with `--json`, the report is its last
//! line), so that a caller that keeps the results does not have to sift the progress out.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Subcommand};
use relocd_core::mission::Mission;
use relocd_tools::sitl::report;
use relocd_tools::sitl::{harness, replay, sequence};

use super::replay_options;

#[derive(Args)]
pub struct ReplayArgs {
    /// Mission file (see missions/).
    #[arg(required_unless_present_any = ["bag", "recording"])]
    mission: Option<PathBuf>,
    /// Replay a rosbag2 MCAP file instead of a mission: its `ros2` topics (odometry, stereo
    /// images) through the bridge's rules into the daemon, in lockstep (needs --params).
    #[arg(long, conflicts_with = "mission", requires = "params")]
    bag: Option<PathBuf>,
    /// Replay a flight recording (`relocd run --record`) through a fresh daemon and compare
    /// its loops and merges with the live run's; its own parameters unless --params is given.
    #[arg(long, conflicts_with_all = ["mission", "bag"])]
    recording: Option<PathBuf>,
    /// With --bag: the parameters (ros2 topics and extrinsic, camera calibration) of the
    /// vehicle that recorded it. With --recording: parameters to try instead of the recorded.
    #[arg(long)]
    params: Option<PathBuf>,
    /// The daemon records the replayed flight into this MCAP file (as `relocd run --record`).
    #[arg(long, conflicts_with = "recording")]
    record: Option<PathBuf>,
    /// With --bag: ground truth of the FLU body as a TUM file, for the ATE.
    #[arg(long, requires = "bag")]
    ground_truth: Option<PathBuf>,
    /// Folder for the report, the .tlog, the TUM files and the plots.
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    /// Pace the replay on the wall clock (default: deterministic lockstep, as fast as the
    /// daemon goes).
    #[arg(long)]
    realtime: bool,
    /// Where rendered sequences are cached (default: build/sitl/cache in a checkout,
    /// ~/.cache/relocd installed).
    #[arg(long)]
    cache: Option<PathBuf>,
    /// Folder of texture photographs (default: build/textures from ./setup.sh, or the
    /// package's).
    #[arg(long)]
    textures: Option<PathBuf>,
    /// Print the report as one JSON object on the last line.
    #[arg(long)]
    json: bool,
    /// How the VIO and keyframes reach the daemon: iceoryx2 (published by the replay), or
    /// ros2 (ROS 2 messages from a Cyclone DDS publisher through `relocd bridge ros2`, always
    /// in real time).
    #[arg(long, value_enum, default_value_t = Input::Iceoryx2)]
    input: Input,
    /// The flight controller: px4 (a model of PX4's MAVLink receiver and its own EKF2, fed an
    /// IMU from the truth; the replay keeps to the wall clock; the default with iceoryx2) or
    /// standin (the pymavlink stand-in that records what arrives; deterministic replays run
    /// as fast as the daemon; the default with ros2).
    #[arg(long, value_enum)]
    autopilot: Option<AutopilotArg>,
    /// The relocd binary that runs the daemon (default: this one): another build flown
    /// through the same replay and autopilot, to compare them.
    #[arg(long)]
    daemon: Option<PathBuf>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum AutopilotArg {
    Px4,
    Standin,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Input {
    Iceoryx2,
    Ros2,
}

#[derive(Subcommand)]
pub enum SitlAction {
    /// Render a mission's stereo sequence in the EuRoC ASL layout (cam0, cam1, ground truth).
    Render {
        mission: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Folder of texture photographs (default: build/textures from ./setup.sh).
        #[arg(long)]
        textures: Option<PathBuf>,
        #[arg(long)]
        json: bool,
    },
}

pub fn command(replay: ReplayArgs, action: Option<SitlAction>) -> anyhow::Result<ExitCode> {
    match action {
        Some(SitlAction::Render {
            mission,
            out,
            textures,
            json,
        }) => {
            let m = Mission::load(&mission).with_context(|| "loading the mission")?;
            let textures = textures.unwrap_or_else(relocd_tools::sitl::render::default_texture_dir);
            let r = relocd_tools::sitl::render::render_sequence(&m, &textures, &out, None)
                .with_context(|| {
                    format!(
                        "rendering mission {} into {}",
                        mission.display(),
                        out.display()
                    )
                })?;
            println!(
                "rendered {} stereo frames into {} in {:.1} s ({:.1} frames/s)",
                r.frames,
                out.display(),
                r.seconds,
                r.frames_per_second
            );
            if json {
                println!("{}", serde_json::to_string(&r)?);
            }
            Ok(ExitCode::SUCCESS)
        }
        None => run_replay(replay),
    }
}

fn run_bag(args: ReplayArgs, bag: PathBuf) -> anyhow::Result<ExitCode> {
    let (Some(out), Some(params)) = (args.out, args.params) else {
        anyhow::bail!("relocd sitl --bag needs --params FILE and --out DIR");
    };
    let mut options = replay_options(
        out.clone(),
        false,
        harness::ReplayInput::Iceoryx2,
        harness::Autopilot::Standin,
    )?;
    options.record = args.record.clone();
    let r = relocd_tools::sitl::bag::run_bag(
        &bag,
        &params,
        args.ground_truth.as_deref(),
        &options,
        &mut |l| eprintln!("{l}"),
    )
    .with_context(|| format!("replaying {}", bag.display()))?;
    let c = &r.bridge;
    println!(
        "bag {}: {} messages ({} on other topics), {} odometry ({} bad, {} out of order), {} images ({} bad), {} VIO samples, {} keyframes, {} sessions",
        r.bag,
        r.messages,
        r.other_topics.values().sum::<u64>(),
        c.odometry_received,
        c.odometry_bad,
        c.odometry_out_of_order,
        c.images_received,
        c.images_bad,
        c.vio_samples_published,
        c.keyframes_published,
        c.sessions
    );
    if let Some(d) = &r.damaged {
        println!("bag damaged: {d}; replayed up to there");
    }
    println!(
        "worlds: {} created, {} unmerged; loops accepted {}; merges {:?}; reset_counter steps {}",
        r.worlds_created, r.worlds_unmerged, r.loops_accepted, r.merges, r.reset_steps
    );
    match r.ate_corrected_m {
        Some(a) => println!(
            "ATE corrected {a:.3} m over {} keyframes of world 0's set",
            r.keyframes_compared
        ),
        None => println!("no ground truth given (--ground-truth): no ATE"),
    }
    let json = serde_json::to_string_pretty(&r)?;
    std::fs::write(out.join("report.json"), &json)
        .with_context(|| format!("writing {}", out.join("report.json").display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(ExitCode::SUCCESS)
}

fn run_recording(args: ReplayArgs, recording: PathBuf) -> anyhow::Result<ExitCode> {
    let Some(out) = args.out else {
        anyhow::bail!("relocd sitl --recording needs --out DIR");
    };
    let options = replay_options(
        out.clone(),
        false,
        harness::ReplayInput::Iceoryx2,
        harness::Autopilot::Standin,
    )?;
    let r = relocd_tools::sitl::recording::run_recording(
        &recording,
        args.params.as_deref(),
        &options,
        &mut |l| eprintln!("{l}"),
    )
    .with_context(|| format!("replaying the recording {}", recording.display()))?;
    println!(
        "recording {}: {} messages, {} VIO samples, {} keyframes ({} without images), {} bad; parameters from {}",
        r.recording,
        r.messages,
        r.vio_samples,
        r.keyframes,
        r.keyframes_without_images,
        r.bad_messages,
        r.params_from
    );
    if let Some(d) = &r.damaged {
        println!("recording damaged: {d}; replayed up to there");
    }
    if r.model_identity_live != r.model_identity_replay {
        println!(
            "descriptor model differs: live {}, replay {}",
            r.model_identity_live, r.model_identity_replay
        );
    }
    for (name, d) in [("live", &r.live), ("replay", &r.replay)] {
        println!(
            "{name}: {} candidates, {} loops accepted, merges {:?}",
            d.candidates,
            d.loops_accepted.len(),
            d.merges
                .iter()
                .map(|m| format!("world {} joined {} ({})", m.world, m.reference, m.link))
                .collect::<Vec<_>>()
        );
    }
    match &r.first_difference {
        None => println!("same loops and merges as the live run"),
        Some(d) => println!("differs from the live run: {d}"),
    }
    let json = serde_json::to_string_pretty(&r)?;
    std::fs::write(out.join("report.json"), &json)
        .with_context(|| format!("writing {}", out.join("report.json").display()))?;
    if args.json {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(ExitCode::SUCCESS)
}

fn run_replay(args: ReplayArgs) -> anyhow::Result<ExitCode> {
    if let Some(bag) = args.bag.clone() {
        return run_bag(args, bag);
    }
    if let Some(recording) = args.recording.clone() {
        return run_recording(args, recording);
    }
    let (Some(mission_file), Some(out)) = (args.mission, args.out) else {
        anyhow::bail!("relocd sitl needs a MISSION file and --out DIR");
    };
    let mission = Mission::load(&mission_file).context("loading the mission")?;
    let textures = args
        .textures
        .unwrap_or_else(relocd_tools::sitl::render::default_texture_dir);
    let cache = args
        .cache
        .unwrap_or_else(|| relocd_core::install::layout().cache_dir.0.clone());
    if mission.fleet.is_some() {
        return run_fleet(
            &mission,
            (args.realtime, args.json),
            args.autopilot,
            &out,
            (&cache, &textures),
        );
    }
    let seq = sequence::prepare_sequence(&mission, &cache, &textures)
        .with_context(|| format!("preparing the sequence of {}", mission_file.display()))?;
    println!(
        "sequence {}: {} stereo frames{}",
        seq.root.display(),
        seq.frames.len(),
        if seq.rendered_now {
            " (rendered now)"
        } else {
            ""
        }
    );
    let vio = sequence::vio_poses(&mission, &seq).context("the mission's VIO")?;
    let input = match args.input {
        Input::Iceoryx2 => harness::ReplayInput::Iceoryx2,
        Input::Ros2 => harness::ReplayInput::Ros2,
    };
    let realtime = args.realtime || input == harness::ReplayInput::Ros2;
    let autopilot = match (args.autopilot, input) {
        (Some(AutopilotArg::Standin), _) | (None, harness::ReplayInput::Ros2) => {
            harness::Autopilot::Standin
        }
        (Some(AutopilotArg::Px4) | None, harness::ReplayInput::Iceoryx2) => {
            harness::Autopilot::Px4Model
        }
        (Some(AutopilotArg::Px4), harness::ReplayInput::Ros2) => anyhow::bail!(
            "--autopilot px4 needs --input iceoryx2: the ROS 2 publisher keeps its own schedule, which the model's IMU cannot follow; use --autopilot standin"
        ),
    };
    let mut options = replay_options(out.clone(), realtime, input, autopilot)?;
    options.record = args.record.clone();
    if let Some(daemon) = args.daemon.clone() {
        options.daemon_bin = daemon;
    }
    let record = replay::run_replay(&mission, &seq, &vio, &options, &mut |l| eprintln!("{l}"))
        .context("replaying the mission through the daemon")?;
    let r = report::build_report(&mission, &seq, &record, realtime, &out)
        .context("building the report")?;
    let json = serde_json::to_string_pretty(&r)?;
    std::fs::write(out.join("report.json"), &json)
        .with_context(|| format!("writing {}", out.join("report.json").display()))?;
    for line in report::summary_lines(&r) {
        println!("{line}");
    }
    println!("report, .tlog, TUM files and plots in {}", out.display());
    if args.json {
        // The headline timing figures also at the top level, beside the accuracy ones.
        let mut v = serde_json::to_value(&r)?;
        if let Some(obj) = v.as_object_mut() {
            obj.insert("realtime_factor".into(), r.timing.realtime_factor.into());
            obj.insert("peak_rss_mb".into(), r.timing.peak_rss_mb.into());
        }
        println!("{v}");
    }
    Ok(ExitCode::SUCCESS)
}

/// A fleet mission: its vehicles at once, each report in `out/vID/`, the fleet's in
/// `out/report.json`.
fn run_fleet(
    mission: &Mission,
    (realtime, json_line): (bool, bool),
    autopilot: Option<AutopilotArg>,
    out: &std::path::Path,
    (cache, textures): (&std::path::Path, &std::path::Path),
) -> anyhow::Result<ExitCode> {
    let autopilot = match autopilot {
        Some(AutopilotArg::Standin) => harness::Autopilot::Standin,
        Some(AutopilotArg::Px4) | None => harness::Autopilot::Px4Model,
    };
    let options = replay_options(
        out.to_path_buf(),
        realtime,
        harness::ReplayInput::Iceoryx2,
        autopilot,
    )?;
    let print = |l: &str| eprintln!("{l}");
    let r = relocd_tools::sitl::fleet::run(mission, &options, (cache, textures), &print)
        .context("flying the fleet mission")?;
    let json = serde_json::to_string_pretty(&r)?;
    let file = out.join("report.json");
    std::fs::write(&file, &json).with_context(|| format!("writing {}", file.display()))?;
    for line in relocd_tools::sitl::fleet::summary_lines(&r) {
        println!("{line}");
    }
    println!(
        "fleet report in {}, each vehicle's in {}/vID",
        file.display(),
        out.display()
    );
    if json_line {
        println!("{}", serde_json::to_string(&r)?);
    }
    Ok(ExitCode::SUCCESS)
}
