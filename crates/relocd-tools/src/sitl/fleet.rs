//! A fleet mission (`fleet:` in the mission, docs/fleet.md): several vehicles at once in one
//! rendered room, each with its own VIO frame, its own `relocd run` and its own autopilot,
//! linked over Zenoh on loopback with user-password authentication; a `relocd station`
//! beside them when the mission asks. Paced on the wall clock (with the PX4 model, whose IMU
//! runs on it), the vehicles fly in step; in lockstep (with the stand-in) they keep to one
//! mission clock (`fleet_clock.rs`), so that a vehicle never flies ahead of what the others have
//! announced. Either way every daemon runs until the last vehicle has landed.
//!
//! The fleet report: for every vehicle but the anchor (the lowest id), the time from its first
//! view of the anchor's area to its world joining the anchor's frame, and its output ATE in
//! that frame; bytes and requests per vehicle; joins whose pose was wrong (false joins).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::error::{SitlError, io};
use super::fleet_clock::{FleetClock, Landing, Seat, user_of};
use super::harness::ReplayOptions;
use super::replay::{ReplayRecord, run_replay};
use super::report::{SitlReport, build_report};
use super::sequence::{self, Sequence};
use super::vio_sim::VioPose;
use crate::eval::place::SamePlace;
use relocd_core::mission::{FleetSpec, Mission, TrajectorySpec, VioSpec};

/// One vehicle of the mission: its id and its mission (the room shared, its own flight and VIO).
struct Vehicle {
    id: u8,
    mission: Mission,
}

/// The vehicles of a fleet mission as missions of their own, all rendering the same room:
/// every room keeps clear of every vehicle's path.
fn vehicles(mission: &Mission, fleet: &FleetSpec) -> Result<Vec<Vehicle>, SitlError> {
    let mut list = vec![Vehicle {
        id: fleet.first_id,
        mission: Mission {
            name: format!("{}-v{}", mission.name, fleet.first_id),
            fleet: None,
            ..mission.clone()
        },
    }];
    for v in &fleet.vehicles {
        let mut scene = mission.scene.clone();
        if let (Some(s), Some(seed)) = (&mut scene, v.scene_seed) {
            s.seed = seed;
        }
        list.push(Vehicle {
            id: v.id,
            mission: Mission {
                name: format!("{}-v{}", mission.name, v.id),
                scene,
                trajectory: Some(TrajectorySpec::Waypoints(v.waypoints.clone())),
                vio: VioSpec {
                    seed: v.vio_seed.unwrap_or(mission.vio.seed + u64::from(v.id)),
                    first_frame: v.vio_frame.clone(),
                    ..mission.vio.clone()
                },
                fleet: None,
                ..mission.clone()
            },
        });
    }
    let mut path: Vec<[f64; 3]> = Vec::new();
    for v in &list {
        for p in super::flight::body_poses(&v.mission)? {
            path.push(p.world_from_body.translation.vector.into());
        }
    }
    for v in &mut list {
        if let Some(scene) = &mut v.mission.scene {
            scene.keep_clear_m.extend(path.iter().copied());
        }
        v.mission.validate(Path::new(&v.mission.name))?;
    }
    Ok(list)
}

/// A free TCP port on loopback for a Zenoh listener.
fn free_tcp_port() -> Result<u16, SitlError> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .map_err(io("binding", Path::new("127.0.0.1:0")))
}

/// The fleet's credentials file (`USER:PASSWORD` per vehicle and the station), mode 600.
fn write_credentials(out: &Path, ids: &[u8]) -> Result<PathBuf, SitlError> {
    let file = std::path::absolute(out.join("fleet.credentials")).map_err(io("resolving", out))?;
    let mut seed = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut seed))
        .map_err(io("reading", Path::new("/dev/urandom")))?;
    let mut rng = relocd_core::util::rng::SimRng::new(u64::from_le_bytes(
        seed[..8].try_into().unwrap_or_default(),
    ));
    let mut text = String::new();
    for user in ids
        .iter()
        .map(|id| user_of(*id))
        .chain(["station".to_string()])
    {
        let password: String = (0..24)
            .map(|_| char::from(b'a' + (rng.uniform() * 26.0) as u8 % 26))
            .collect();
        text.push_str(&format!("{user}:{password}\n"));
    }
    relocd_core::util::text_file::write_atomic(&file, text.as_bytes(), 0o600)
        .map_err(io("writing", &file))?;
    Ok(file)
}

/// The station's fleet id in a fleet mission (above any vehicle's).
const STATION_ID: u8 = 250;
/// After the last vehicle lands, the station gets this long for the last records.
const STATION_SETTLE: Duration = Duration::from_secs(2);

/// `relocd station` as a child process, stopped and started again as the mission says.
struct StationProcess {
    bin: PathBuf,
    params_file: PathBuf,
    dir: PathBuf,
    map: PathBuf,
    child: Option<std::process::Child>,
    runs: usize,
    /// Each stopped run's JSON summary.
    summaries: Vec<serde_json::Value>,
}

impl StationProcess {
    fn start(&mut self) -> Result<(), SitlError> {
        let log_file = self.dir.join(format!("station.{}.log", self.runs));
        let log = std::fs::File::create(&log_file).map_err(io("creating", &log_file))?;
        let child = std::process::Command::new(&self.bin)
            .arg("station")
            .arg("--params")
            .arg(&self.params_file)
            .arg("--state-dir")
            .arg(&self.dir)
            .env(
                "RUST_LOG",
                std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()),
            )
            .stdout(std::process::Stdio::piped())
            .stderr(log)
            .spawn()
            .map_err(io("starting", &self.bin))?;
        self.child = Some(child);
        self.runs += 1;
        Ok(())
    }

    fn stop(&mut self) -> Result<(), SitlError> {
        let Some(child) = self.child.take() else {
            return Ok(());
        };
        super::harness::signal(&child, "TERM");
        let out = child
            .wait_with_output()
            .map_err(io("waiting for", &self.bin))?;
        let text = String::from_utf8_lossy(&out.stdout);
        let summary = text
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str(l).ok())
            .ok_or_else(|| {
                SitlError::Daemon(format!(
                    "relocd station ended ({}) without its summary; see {}",
                    out.status,
                    self.dir.display()
                ))
            })?;
        self.summaries.push(summary);
        Ok(())
    }
}

impl Drop for StationProcess {
    fn drop(&mut self) {
        if let Some(c) = &mut self.child {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Starts the station, stops it for the mission's window, and after the last landing (and
/// [`STATION_SETTLE`]) stops it and lets the vehicles stop.
fn conduct(
    clock: &FleetClock,
    station: &mut StationProcess,
    off: Option<[f64; 2]>,
    print: &(dyn Fn(&str) + Sync),
) -> Result<(), SitlError> {
    let mut phase = 0;
    while let Some(t) = clock.slowest() {
        match off {
            Some([a, _]) if phase == 0 && t >= a => {
                station.stop()?;
                print(&format!("fleet: {t:.1} s: station stopped"));
                phase = 1;
            }
            Some([_, b]) if phase == 1 && t >= b => {
                station.start()?;
                print(&format!("fleet: {t:.1} s: station started again"));
                phase = 2;
            }
            _ => {}
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    std::thread::sleep(STATION_SETTLE);
    let stopped = station.stop();
    clock.release();
    stopped
}

/// The station's figures in the fleet report.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct StationFigures {
    pub map_file: String,
    /// Keyframes in the station's map file (`relocd map info`), and what the vehicles
    /// announced in all: equal when it holds exactly theirs.
    pub map_keyframes: u64,
    pub keyframes_announced: u64,
    pub map_keyframes_in_anchor_frame: u64,
    pub map_loops: u64,
    pub runs: usize,
    /// Each run's summary as it printed it.
    pub summaries: Vec<serde_json::Value>,
    /// The flight that loaded the station's map (`fleet.prior_map_flight`).
    pub prior_map_flight: Option<PriorMapFlight>,
}

/// A flight on the station's map: the second vehicle's flight again, in a new VIO frame.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct PriorMapFlight {
    pub map_keyframes_loaded: u64,
    /// Mission time it relocalized in the map (s).
    pub relocalized_s: Option<f64>,
    /// RMS position error of its output after that, in the map's frame (the anchor's), put
    /// into the truth by the anchor's alignment, not re-aligned (m).
    pub ate_in_map_m: Option<f64>,
}

/// What a fleet mission produced: each vehicle's report, and the fleet's figures.
#[derive(Clone, Debug, serde::Serialize)]
pub struct FleetReport {
    pub mission: String,
    pub fleet: FleetFigures,
    pub station: Option<StationFigures>,
    pub vehicles: BTreeMap<String, SitlReport>,
}

/// The fleet's figures (docs/fleet.md).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FleetFigures {
    /// The vehicle whose frame anchors the fleet (the lowest id).
    pub anchor: u8,
    /// The largest over vehicles of [`VehicleFleetFigures::join_delay_s`]; `None` when a
    /// vehicle never joined.
    pub join_delay_s: Option<f64>,
    /// The largest over vehicles of [`VehicleFleetFigures::ate_in_anchor_m`].
    pub ate_in_anchor_m: Option<f64>,
    pub false_joins: u64,
    /// The largest keyframe record a vehicle sent (bytes).
    pub record_bytes_max: u64,
    pub per_vehicle: BTreeMap<String, VehicleFleetFigures>,
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct VehicleFleetFigures {
    /// Mission time of its first keyframe that sees a place the anchor flew before (s).
    pub first_view_of_anchor_area_s: Option<f64>,
    /// Mission time its world joined the anchor's frame (s).
    pub joined_anchor_s: Option<f64>,
    /// `joined_anchor_s − first_view_of_anchor_area_s`; negative when the join came from a
    /// view wider apart than the same-place rule counts.
    pub join_delay_s: Option<f64>,
    /// RMS position error of its output after the join, in the anchor's frame (put into the
    /// truth by the alignment of the anchor's own keyframes, not re-aligned) (m).
    pub ate_in_anchor_m: Option<f64>,
    /// Its output's `reset_counter` steps, and the frame changes that call for one.
    pub reset_steps: u64,
    pub expected_reset_steps: u64,
    pub keyframes_announced: u64,
    pub bytes_sent: u64,
    pub bytes_per_keyframe: Option<f64>,
    pub keyframe_record_bytes_max: u64,
    pub peer_keyframes: u64,
    pub feature_requests: u64,
    pub feature_requests_failed: u64,
    pub feature_requests_over_budget: u64,
    pub records_dropped: BTreeMap<String, u64>,
    /// Joins whose output landed more than [`FALSE_JOIN_M`] from the truth in the anchor frame.
    pub false_joins: u64,
    /// Worlds its pose graph joined: with one world per vehicle, each is a join of two
    /// vehicles' frames (its own into a peer's, or a peer's into its own).
    pub merges: u64,
}

/// A join that puts the output this far off (median over the 2 s after it) is a false join.
pub const FALSE_JOIN_M: f64 = 0.5;

/// Runs a fleet mission: renders every vehicle's sequence, flies them at once and reports.
pub fn run(
    mission: &Mission,
    options: &ReplayOptions,
    (cache, textures): (&Path, &Path),
    print: &(dyn Fn(&str) + Sync),
) -> Result<FleetReport, SitlError> {
    let Some(fleet) = &mission.fleet else {
        return Err(SitlError::Setup(format!(
            "{} is not a fleet mission",
            mission.name
        )));
    };
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(io("creating", out))?;
    let list = vehicles(mission, fleet)?;
    let mut flights: Vec<(Sequence, Vec<VioPose>)> = Vec::new();
    for v in &list {
        let seq = sequence::prepare_sequence(&v.mission, cache, textures)?;
        print(&format!(
            "fleet: vehicle {} sequence {}: {} frames{}",
            v.id,
            seq.root.display(),
            seq.frames.len(),
            if seq.rendered_now {
                " (rendered now)"
            } else {
                ""
            }
        ));
        let vio = sequence::vio_poses(&v.mission, &seq)?;
        flights.push((seq, vio));
    }
    let ids: Vec<u8> = list.iter().map(|v| v.id).collect();
    let credentials = write_credentials(out, &ids)?;
    let ports: Vec<u16> = list
        .iter()
        .map(|_| free_tcp_port())
        .collect::<Result<_, _>>()?;
    let clock = FleetClock::new(list.len());
    let seats: Vec<Seat> = (0..list.len())
        .map(|i| Seat {
            index: i,
            clock: clock.clone(),
            vehicle_id: ids[i],
            listen: format!("tcp/127.0.0.1:{}", ports[i]),
            // Each vehicle dials those before it: one link per pair.
            connect: ports[..i]
                .iter()
                .map(|p| format!("tcp/127.0.0.1:{p}"))
                .collect::<Vec<_>>()
                .join(","),
            peers: ids
                .iter()
                .filter(|&&o| o != ids[i])
                .map(u8::to_string)
                .collect::<Vec<_>>()
                .join(","),
            credentials: credentials.clone(),
        })
        .collect();
    let mut station = match fleet.station {
        true => Some(station_process(
            &list[0].mission,
            &flights[0].0,
            options,
            (&ports, &ids),
            &credentials,
        )?),
        false => None,
    };
    if let Some(s) = &mut station {
        s.start()?;
    } else {
        clock.release();
    }
    let mut conducted = Ok(());
    let records: Vec<Result<ReplayRecord, SitlError>> = std::thread::scope(|scope| {
        if let Some(s) = &mut station {
            let clock = clock.clone();
            let off = fleet.station_off_s;
            let conducted = &mut conducted;
            scope.spawn(move || *conducted = conduct(&clock, s, off, print));
        }
        let handles: Vec<_> = list
            .iter()
            .zip(&flights)
            .zip(&seats)
            .map(|((v, (seq, vio)), seat)| {
                let opts = ReplayOptions {
                    out: out.join(format!("v{}", v.id)),
                    fleet: Some(seat.clone()),
                    ..options.clone()
                };
                let landing = Landing(seat.clone());
                scope.spawn(move || {
                    let _landing = landing;
                    let id = v.id;
                    run_replay(&v.mission, seq, vio, &opts, &mut |l| {
                        print(&format!("vehicle {id}: {l}"))
                    })
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(SitlError::Setup("a vehicle's thread panicked".into())))
            })
            .collect()
    });
    conducted?;
    let mut done = Vec::new();
    for (v, r) in list.iter().zip(records) {
        done.push(r.map_err(|e| SitlError::Setup(format!("vehicle {}: {e}", v.id)))?);
    }
    let mut reports = BTreeMap::new();
    for ((v, (seq, _)), record) in list.iter().zip(&flights).zip(&done) {
        let dir = out.join(format!("v{}", v.id));
        let r = build_report(&v.mission, seq, record, options.realtime, &dir)?;
        let json = serde_json::to_string_pretty(&r).map_err(|e| SitlError::Setup(e.to_string()))?;
        std::fs::write(dir.join("report.json"), json).map_err(io("writing", &dir))?;
        reports.insert(format!("v{}", v.id), r);
    }
    let fleet_figures = figures(options.realtime, &list, &flights, &done, &reports)?;
    let mut station = station
        .map(|s| station_figures(&s, &fleet_figures))
        .transpose()?;
    if let Some(st) = &mut station
        && fleet.prior_map_flight
    {
        let truth_from_anchor = super::report::truth_from_first_set(&done[0])?;
        st.prior_map_flight = Some(prior_map_flight(
            &list[1].mission,
            &flights[1].0,
            options,
            Path::new(&st.map_file),
            &truth_from_anchor,
            print,
        )?);
    }
    Ok(FleetReport {
        mission: mission.name.clone(),
        fleet: fleet_figures,
        station,
        vehicles: reports,
    })
}

/// The station's parameters (the first vehicle's camera and model, `fleet.*` dialling every
/// vehicle, the map in its folder) and its process, not started.
fn station_process(
    first: &Mission,
    seq: &Sequence,
    options: &ReplayOptions,
    (ports, ids): (&[u16], &[u8]),
    credentials: &Path,
) -> Result<StationProcess, SitlError> {
    let dir =
        std::path::absolute(options.out.join("station")).map_err(io("resolving", &options.out))?;
    if dir.exists() {
        std::fs::remove_dir_all(&dir).map_err(io("clearing", &dir))?;
    }
    std::fs::create_dir_all(&dir).map_err(io("creating", &dir))?;
    let mut p = super::replay::daemon_params(first, seq, "relocd/sitl/station", 9)?;
    let f = &mut p.fleet;
    f.enabled = true;
    f.vehicle_id = STATION_ID;
    f.listen = String::new();
    f.connect = ports
        .iter()
        .map(|p| format!("tcp/127.0.0.1:{p}"))
        .collect::<Vec<_>>()
        .join(",");
    f.peers = ids.iter().map(u8::to_string).collect::<Vec<_>>().join(",");
    f.user = "station".to_string();
    f.credentials_file = credentials.display().to_string();
    f.station_write_s = 1.0;
    let map = dir.join("fleet.relocd");
    p.map.path = map.display().to_string();
    let params_file = dir.join("params.yaml");
    std::fs::write(&params_file, p.to_documented_yaml()).map_err(io("writing", &params_file))?;
    Ok(StationProcess {
        bin: options.daemon_bin.clone(),
        params_file,
        dir,
        map,
        child: None,
        runs: 0,
        summaries: Vec::new(),
    })
}

/// What the station's file holds, against what the vehicles announced.
fn station_figures(s: &StationProcess, fleet: &FleetFigures) -> Result<StationFigures, SitlError> {
    let info = relocd_flight::map_store::MapStore::open_header(&s.map, false)
        .and_then(|m| m.info())
        .map_err(|e| SitlError::Setup(format!("the station's map: {e}")))?;
    Ok(StationFigures {
        map_file: s.map.display().to_string(),
        map_keyframes: info.keyframes,
        keyframes_announced: fleet
            .per_vehicle
            .values()
            .map(|v| v.keyframes_announced)
            .sum(),
        map_keyframes_in_anchor_frame: info.keyframes_in_map,
        map_loops: info.loops,
        runs: s.runs,
        summaries: s.summaries.clone(),
        prior_map_flight: None,
    })
}

/// Flies `mission` (its sequence `seq`) again in a new VIO frame, with the station's `map` as
/// its prior map (read only), and says whether and how well it relocalized in it.
fn prior_map_flight(
    mission: &Mission,
    seq: &Sequence,
    options: &ReplayOptions,
    map: &Path,
    truth_from_anchor: &nalgebra::Isometry3<f64>,
    print: &(dyn Fn(&str) + Sync),
) -> Result<PriorMapFlight, SitlError> {
    let out = options.out.join("prior_map_flight");
    std::fs::create_dir_all(&out).map_err(io("creating", &out))?;
    let copy = std::path::absolute(out.join("map.relocd")).map_err(io("resolving", &out))?;
    std::fs::copy(map, &copy).map_err(io("copying", map))?;
    let mut params = mission
        .params
        .clone()
        .unwrap_or_else(|| serde_norway::Value::Mapping(Default::default()));
    let map_section = serde_norway::to_value(serde_json::json!({
        "path": copy.display().to_string(),
        "keep": "none",
    }))
    .map_err(|e| SitlError::Params(e.to_string()))?;
    if let serde_norway::Value::Mapping(m) = &mut params {
        m.insert("map".into(), map_section);
    }
    let flight = Mission {
        name: format!("{}-prior-map", mission.name),
        vio: VioSpec {
            seed: mission.vio.seed + 100,
            first_frame: relocd_core::mission::VioFrame {
                origin_m: [4.0, 1.0, 0.0],
                yaw_deg: 200.0,
            },
            ..mission.vio.clone()
        },
        params: Some(params),
        ..mission.clone()
    };
    let vio = sequence::vio_poses(&flight, seq)?;
    let opts = ReplayOptions {
        out: out.clone(),
        fleet: None,
        ..options.clone()
    };
    let record = run_replay(&flight, seq, &vio, &opts, &mut |l| {
        print(&format!("prior-map flight: {l}"))
    })?;
    let stages = record.summary.stages.clone().unwrap_or_default();
    let t0 = record.samples.first().map_or(0, |s| s.t_ns);
    let map_stats = stages.map.clone().unwrap_or_default();
    let relocalized = map_stats.relocalized_t_ns;
    let ate_in_map_m = match relocalized {
        Some(t) => {
            let e = super::report::output_errors_after(
                &record,
                t,
                truth_from_anchor,
                options.realtime,
            )?;
            (!e.is_empty())
                .then(|| (e.iter().map(|(_, e)| e * e).sum::<f64>() / e.len() as f64).sqrt())
        }
        None => None,
    };
    Ok(PriorMapFlight {
        map_keyframes_loaded: map_stats.loaded_keyframes,
        relocalized_s: relocalized.map(|t| (t - t0) as f64 * 1e-9),
        ate_in_map_m,
    })
}

/// The fleet's figures from the vehicles' records.
fn figures(
    realtime: bool,
    list: &[Vehicle],
    flights: &[(Sequence, Vec<VioPose>)],
    records: &[ReplayRecord],
    reports: &BTreeMap<String, SitlReport>,
) -> Result<FleetFigures, SitlError> {
    let anchor_at = (0..list.len()).min_by_key(|&i| list[i].id).unwrap_or(0);
    let anchor = &records[anchor_at];
    let t0 = |r: &ReplayRecord| r.samples.first().map_or(0, |s| s.t_ns);
    let (a0, anchor_id) = (t0(anchor), list[anchor_at].id);
    let camera = super::report::camera_of_samples(&flights[anchor_at].0)?;
    let same = SamePlace::default();
    let anchor_keyframes: Vec<_> = anchor.samples.iter().filter(|s| s.keyframe).collect();
    let truth_from_anchor = super::report::truth_from_first_set(anchor)?;
    let mut f = FleetFigures {
        anchor: anchor_id,
        ..FleetFigures::default()
    };
    let mut delays = Vec::new();
    let mut ates = Vec::new();
    for (i, v) in list.iter().enumerate() {
        let r = &records[i];
        let stages = r.summary.stages.clone().unwrap_or_default();
        let counts = stages.fleet.clone().unwrap_or_default();
        let report = &reports[&format!("v{}", v.id)];
        let mut vf = VehicleFleetFigures {
            reset_steps: report.reset_steps,
            expected_reset_steps: report.expected_reset_steps,
            keyframes_announced: counts.keyframes_announced,
            bytes_sent: counts.bytes_sent,
            bytes_per_keyframe: (counts.keyframes_announced > 0)
                .then(|| counts.bytes_sent as f64 / counts.keyframes_announced as f64),
            keyframe_record_bytes_max: counts.keyframe_record_bytes_max,
            peer_keyframes: counts.peer_keyframes,
            feature_requests: counts.feature_requests,
            feature_requests_failed: counts.feature_requests_failed,
            feature_requests_over_budget: counts.feature_requests_over_budget,
            records_dropped: counts.dropped.clone(),
            merges: stages.merges.len() as u64,
            ..VehicleFleetFigures::default()
        };
        f.record_bytes_max = f.record_bytes_max.max(counts.keyframe_record_bytes_max);
        if i != anchor_at {
            let b0 = t0(r);
            let secs = |t_ns: i64, base: i64| (t_ns - base) as f64 * 1e-9;
            let cam_b = super::report::camera_of_samples(&flights[i].0)?;
            let first_view = r.samples.iter().filter(|s| s.keyframe).find(|q| {
                let t = secs(q.t_ns, b0);
                anchor_keyframes
                    .iter()
                    .any(|m| secs(m.t_ns, a0) < t && same.cameras(&cam_b(q), &camera(m)))
            });
            vf.first_view_of_anchor_area_s = first_view.map(|q| secs(q.t_ns, b0));
            let join = stages
                .fleet_joins
                .iter()
                .find(|j| j.frame_vehicle == u16::from(anchor_id));
            vf.joined_anchor_s = join.map(|j| secs(j.t_ns, b0));
            vf.join_delay_s = vf
                .joined_anchor_s
                .zip(vf.first_view_of_anchor_area_s)
                .map(|(j, v)| j - v);
            if let Some(j) = join {
                let errors =
                    super::report::output_errors_after(r, j.t_ns, &truth_from_anchor, realtime)?;
                if !errors.is_empty() {
                    let sq: Vec<f64> = errors.iter().map(|(_, e)| e * e).collect();
                    vf.ate_in_anchor_m = Some((sq.iter().sum::<f64>() / sq.len() as f64).sqrt());
                    let mut early: Vec<f64> = errors
                        .iter()
                        .filter(|(t, _)| *t <= j.t_ns + 2_000_000_000)
                        .map(|(_, e)| *e)
                        .collect();
                    early.sort_by(f64::total_cmp);
                    if early
                        .get(early.len() / 2)
                        .is_some_and(|m| *m > FALSE_JOIN_M)
                    {
                        vf.false_joins += 1;
                    }
                }
            }
            delays.push(vf.join_delay_s);
            ates.push(vf.ate_in_anchor_m);
            f.false_joins += vf.false_joins;
        }
        f.per_vehicle.insert(format!("v{}", v.id), vf);
    }
    f.join_delay_s = delays
        .iter()
        .copied()
        .collect::<Option<Vec<f64>>>()
        .and_then(|d| d.into_iter().reduce(f64::max));
    f.ate_in_anchor_m = ates
        .iter()
        .copied()
        .collect::<Option<Vec<f64>>>()
        .and_then(|d| d.into_iter().reduce(f64::max));
    Ok(f)
}

/// The fleet figures as lines for the terminal.
pub fn summary_lines(r: &FleetReport) -> Vec<String> {
    let f = &r.fleet;
    let opt = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.3} {unit}"));
    let mut lines = vec![format!(
        "fleet {}: anchor vehicle {}, join delay {} (largest), ATE in the anchor's frame {}, {} false joins, keyframe records <= {} B",
        r.mission,
        f.anchor,
        opt(f.join_delay_s, "s"),
        opt(f.ate_in_anchor_m, "m"),
        f.false_joins,
        f.record_bytes_max
    )];
    if let Some(st) = &r.station {
        lines.push(format!(
            "station: {} keyframes in {} ({} of them in the anchor's frame, {} loops), {} announced by the vehicles, {} runs",
            st.map_keyframes,
            st.map_file,
            st.map_keyframes_in_anchor_frame,
            st.map_loops,
            st.keyframes_announced,
            st.runs
        ));
        if let Some(p) = &st.prior_map_flight {
            lines.push(format!(
                "prior-map flight: {} map keyframes loaded, relocalized at {}, ATE in the map's frame {}",
                p.map_keyframes_loaded,
                opt(p.relocalized_s, "s"),
                opt(p.ate_in_map_m, "m")
            ));
        }
    }
    for (name, v) in &f.per_vehicle {
        lines.push(format!(
            "  {name}: first view of the anchor's area {}, joined {}, {} keyframes announced, {} B sent ({} per keyframe), {} peer keyframes, {} feature requests ({} failed, {} over budget), reset steps {}/{}, dropped {:?}",
            opt(v.first_view_of_anchor_area_s, "s"),
            opt(v.joined_anchor_s, "s"),
            v.keyframes_announced,
            v.bytes_sent,
            v.bytes_per_keyframe.map_or("-".into(), |b| format!("{b:.0} B")),
            v.peer_keyframes,
            v.feature_requests,
            v.feature_requests_failed,
            v.feature_requests_over_budget,
            v.reset_steps,
            v.expected_reset_steps,
            v.records_dropped
        ));
    }
    lines
}

/// `relocd eval fleet-negatives`: pairs of vehicles that fly different rooms at once, linked as a
/// fleet; none may join the other's frame.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct NegativesReport {
    pub pairs: usize,
    /// Joins over all pairs and both vehicles (each vehicle's pose-graph merges).
    pub joins: u64,
    /// Peers' keyframes taken and feature requests made, over all pairs: the candidates were
    /// looked at, not ignored.
    pub peer_keyframes: u64,
    pub feature_requests: u64,
    /// Per pair: (its two rooms' seeds, its joins).
    pub per_pair: Vec<(u64, u64, u64)>,
}

/// Flies `pairs` pairs: vehicle 1 in one room, vehicle 2 in another, each a lap of its room at
/// 10 Hz, in lockstep with the stand-in.
pub fn negatives(
    pairs: usize,
    options: &ReplayOptions,
    (cache, textures): (&Path, &Path),
    print: &(dyn Fn(&str) + Sync),
) -> Result<NegativesReport, SitlError> {
    let lap = |x0: f64| -> Vec<relocd_core::mission::Waypoint> {
        [
            (0.0, [x0, 3.0, 1.3], 180.0),
            (3.0, [x0, 1.8, 1.4], 250.0),
            (6.0, [x0 + 1.5, 2.0, 1.5], 330.0),
            (9.0, [x0 + 1.8, 3.8, 1.4], 60.0),
            (12.0, [x0 + 0.5, 4.2, 1.3], 140.0),
        ]
        .into_iter()
        .map(
            |(t_s, position_m, yaw_deg)| relocd_core::mission::Waypoint {
                t_s,
                position_m,
                yaw_deg,
            },
        )
        .collect()
    };
    let mut report = NegativesReport {
        pairs,
        ..NegativesReport::default()
    };
    for i in 0..pairs {
        let (a, b) = (100 + i as u64, 500 + i as u64);
        let mission = Mission {
            name: format!("fleet-negative{i}"),
            camera_rate_hz: 10.0,
            dataset: None,
            scene: Some(relocd_core::mission::SceneSpec {
                room_size_m: [8.0, 6.0, 3.0],
                seed: a,
                boxes: 3,
                pillars: 2,
                keep_clear_m: Vec::new(),
            }),
            trajectory: Some(TrajectorySpec::Waypoints(lap(2.0))),
            render: relocd_core::mission::RenderSpec::default(),
            vio: VioSpec::default(),
            replay: relocd_core::mission::ReplaySpec { keyframe_every: 1 },
            params: None,
            folder: PathBuf::new(),
            kidnaps: Vec::new(),
            fleet: Some(FleetSpec {
                first_id: 1,
                vehicles: vec![relocd_core::mission::FleetVehicle {
                    id: 2,
                    waypoints: lap(3.5),
                    vio_frame: relocd_core::mission::VioFrame {
                        origin_m: [3.5, 3.0, 0.0],
                        yaw_deg: 90.0,
                    },
                    vio_seed: None,
                    scene_seed: Some(b),
                }],
                station: false,
                station_off_s: None,
                prior_map_flight: false,
            }),
        };
        mission.validate(Path::new(&mission.name))?;
        let opts = ReplayOptions {
            out: options.out.join(format!("pair{i}")),
            ..options.clone()
        };
        let r = run(&mission, &opts, (cache, textures), &|_| {})?;
        let joins: u64 = r.fleet.per_vehicle.values().map(|v| v.merges).sum();
        report.joins += joins;
        report.peer_keyframes += r
            .fleet
            .per_vehicle
            .values()
            .map(|v| v.peer_keyframes)
            .sum::<u64>();
        report.feature_requests += r
            .fleet
            .per_vehicle
            .values()
            .map(|v| v.feature_requests)
            .sum::<u64>();
        report.per_pair.push((a, b, joins));
        print(&format!(
            "fleet negatives {}/{pairs}: rooms {a} and {b}, {joins} joins",
            i + 1
        ));
    }
    Ok(report)
}
