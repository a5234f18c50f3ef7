//! The replay rig of file inputs (a rosbag2 bag, a flight recording): a pymavlink stand-in as
//! the flight controller, a real `relocd run` on the given parameters, and iceoryx2 publishers
//! that wait, after each message, until the daemon has handled it (lockstep).

use std::path::{Path, PathBuf};
use std::time::Instant;

use super::error::{SitlError, io};
use super::harness::{
    DaemonWatch, Guard, LINK_FLUSH, PROGRESS_LINE_PERIOD, ReplayOptions, STEP_TIMEOUT, Service,
    free_udp_port, progress_subscriber, signal, start_daemon, start_standin,
};
use relocd_core::ipc::{self, KeyframeHeader, Progress, VioSample};
use relocd_core::params::Params;
use relocd_flight::daemon::RunSummary;

/// A running daemon fed in lockstep.
pub(super) struct Rig {
    daemon: DaemonWatch,
    standin: Guard,
    vio: iceoryx2::port::publisher::Publisher<Service, VioSample, ()>,
    keyframes: Option<iceoryx2::port::publisher::Publisher<Service, [u8], KeyframeHeader>>,
    node: iceoryx2::node::Node<Service>,
    keyframe_service: String,
    /// Wake the daemon after each send: VIO, keyframes.
    wakers: [ipc::Waker; 2],
    sent: Progress,
    /// The daemon's keyframe trajectory (`--trajectory-out`), written when it stops.
    pub(super) trajectory_csv: PathBuf,
}

impl Rig {
    /// Starts the stand-in and the daemon on `params` with this replay's own services and
    /// link (`label` names the services); `options.out` gets `params.yaml`, the daemon's log
    /// and `flight.tlog`.
    pub(super) fn start(
        mut params: Params,
        options: &ReplayOptions,
        label: &str,
    ) -> Result<Rig, SitlError> {
        let out = &options.out;
        let service = format!("relocd/sitl/{}/{label}", std::process::id());
        params.ipc.vio_service = format!("{service}/vio");
        params.ipc.keyframe_service = format!("{service}/kf");
        params.ipc.progress_service = format!("{service}/progress");
        let port = free_udp_port()?;
        params.mavlink.connection = format!("udpout:127.0.0.1:{port}");
        let params_file = out.join("params.yaml");
        std::fs::write(&params_file, params.to_documented_yaml())
            .map_err(io("writing", &params_file))?;
        let trajectory_csv = out.join("keyframes.csv");
        let standin = start_standin(options, port, &out.join("flight.tlog"))?;
        let child = start_daemon(options, &params_file, &trajectory_csv, 0)?;
        let mut daemon = DaemonWatch {
            child,
            progress: progress_subscriber(&params)?,
            latest: Progress::default(),
        };
        daemon.started()?;
        let node = ipc::node()?;
        let vio = ipc::vio_service(&node, &params.ipc.vio_service)?
            .publisher_builder()
            .create()
            .map_err(ipc::port_err("VIO publisher", &params.ipc.vio_service))?;
        let wakers = [
            ipc::Waker::new(&node, &params.ipc.vio_service)?,
            ipc::Waker::new(&node, &params.ipc.keyframe_service)?,
        ];
        Ok(Rig {
            daemon,
            standin,
            vio,
            keyframes: None,
            node,
            keyframe_service: params.ipc.keyframe_service.clone(),
            wakers,
            sent: Progress::default(),
            trajectory_csv,
        })
    }

    pub(super) fn vio(&mut self, s: VioSample) -> Result<(), SitlError> {
        self.vio
            .loan_uninit()
            .map_err(ipc::port_err("VIO loan", "replay"))?
            .write_payload(s)
            .send()
            .map_err(ipc::port_err("VIO send", "replay"))?;
        self.wakers[0].wake();
        self.sent.vio_handled += 1;
        Ok(())
    }

    /// Publishes a keyframe of `len` payload bytes, byte `i` being `byte_at(i)`.
    pub(super) fn keyframe(
        &mut self,
        header: KeyframeHeader,
        len: usize,
        byte_at: impl FnMut(usize) -> u8,
    ) -> Result<(), SitlError> {
        if self.keyframes.is_none() {
            self.keyframes = Some(
                ipc::keyframe_service(&self.node, &self.keyframe_service)?
                    .publisher_builder()
                    .initial_max_slice_len(len.max(1))
                    .allocation_strategy(iceoryx2::prelude::AllocationStrategy::PowerOfTwo)
                    .create()
                    .map_err(ipc::port_err("keyframe publisher", &self.keyframe_service))?,
            );
        }
        let Some(p) = &self.keyframes else {
            return Ok(());
        };
        let mut sample = p
            .loan_slice_uninit(len)
            .map_err(ipc::port_err("keyframe loan", &self.keyframe_service))?;
        *sample.user_header_mut() = header;
        sample
            .write_from_fn(byte_at)
            .send()
            .map_err(ipc::port_err("keyframe send", &self.keyframe_service))?;
        self.wakers[1].wake();
        self.sent.keyframes_handled += 1;
        Ok(())
    }

    /// Waits until the daemon has handled everything sent.
    pub(super) fn step(&mut self, what: &str) -> Result<(), SitlError> {
        let want = self.sent;
        self.daemon.wait_for(
            |p| p.vio_handled >= want.vio_handled && p.keyframes_handled >= want.keyframes_handled,
            STEP_TIMEOUT,
            what,
        )
    }

    /// Stops the daemon (its summary) and the stand-in.
    pub(super) fn stop(mut self, options: &ReplayOptions) -> Result<RunSummary, SitlError> {
        std::thread::sleep(LINK_FLUSH);
        let summary = self.daemon.stop(&options.daemon_bin)?;
        if let Some(mut c) = self.standin.0.take() {
            signal(&c, "TERM");
            let _ = c.wait();
        }
        Ok(summary)
    }
}

/// How far a pass over an MCAP file got.
pub(super) struct McapPass {
    pub(super) messages: u64,
    /// Set when the file ended in damage: what the reader said.
    pub(super) damaged: Option<String>,
}

/// Hands the messages of an MCAP file to `each`, in file order, until its end or its first
/// damage. Damage (a truncated chunk, as a killed recorder leaves) ends the pass with a
/// warning naming `file`, so that what came before still replays. Every
/// `PROGRESS_LINE_PERIOD` it prints `progress` of the state and the messages so far.
pub(super) fn mcap_pass<S>(
    file: &Path,
    stream: mcap::MessageStream<'_>,
    state: &mut S,
    mut each: impl FnMut(&mut S, &mcap::Message<'_>) -> Result<(), SitlError>,
    progress: impl Fn(&S, u64) -> String,
    print: &mut dyn FnMut(&str),
) -> Result<McapPass, SitlError> {
    let (mut messages, mut damaged) = (0u64, None);
    let mut last_line = Instant::now();
    for m in stream {
        let m = match m {
            Ok(m) => m,
            Err(e) => {
                let note = format!("damaged after {messages} messages: {e}");
                tracing::warn!(file = %file.display(), "{note}; the replay ends here");
                damaged = Some(note);
                break;
            }
        };
        messages += 1;
        each(state, &m)?;
        if last_line.elapsed() >= PROGRESS_LINE_PERIOD {
            last_line = Instant::now();
            print(&progress(state, messages));
        }
    }
    Ok(McapPass { messages, damaged })
}
