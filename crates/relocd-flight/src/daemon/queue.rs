//! The bounded queue in front of the image stages. Pushing never blocks: when
//! `camera.queue_keyframes` keyframes wait, the oldest is dropped and counted, so the VIO path
//! that fills it never waits on images. World markers are never dropped, so the pose graph sees
//! worlds in order with their keyframes.

use std::collections::VecDeque;
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Instant;

use nalgebra::Isometry3;

use crate::pose_graph::worlds::{NewWorldCause, WorldId};

/// One accepted keyframe on its way through the stages; the images are freed in `describe`.
pub struct KeyframeJob {
    /// Accepted-keyframe number from 1; also the keyframe's id in the detector and the graph.
    pub seq: u64,
    pub t_ns: i64,
    pub world: WorldId,
    pub vio_session: u64,
    /// VIO pose at the exposure: FLU body in the VIO world (ENU).
    pub world_from_body: Isometry3<f64>,
    pub width: u32,
    pub height: u32,
    /// Row-major mono8 without padding.
    pub left: Vec<u8>,
    pub right: Vec<u8>,
    pub enqueued: Instant,
}

/// What flows through the stages, in order.
pub enum StageItem {
    Keyframe(KeyframeJob),
    /// A new world starts; never dropped, so the graph sees worlds in order with keyframes.
    NewWorld {
        world: WorldId,
        t_ns: i64,
        cause: NewWorldCause,
    },
}

struct QueueState {
    items: VecDeque<StageItem>,
    keyframes: usize,
    closed: bool,
    dropped: u64,
    max_depth: usize,
}

/// The bounded queue in front of the image stages: pushing never blocks; when `capacity`
/// keyframes wait, the oldest is dropped (world markers are kept).
pub struct StageQueue {
    state: Mutex<QueueState>,
    ready: Condvar,
    capacity: usize,
}

impl StageQueue {
    pub fn new(capacity: usize) -> Self {
        Self {
            state: Mutex::new(QueueState {
                items: VecDeque::new(),
                keyframes: 0,
                closed: false,
                dropped: 0,
                max_depth: 0,
            }),
            ready: Condvar::new(),
            capacity: capacity.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, QueueState> {
        // A panicking stage leaves plain data behind; the queue stays usable.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues an item; returns the `seq` of a keyframe dropped to make room.
    pub fn push(&self, item: StageItem) -> Option<u64> {
        let mut s = self.lock();
        let mut dropped = None;
        if let StageItem::Keyframe(_) = item {
            if s.keyframes >= self.capacity
                && let Some(i) = s
                    .items
                    .iter()
                    .position(|x| matches!(x, StageItem::Keyframe(_)))
                && let Some(StageItem::Keyframe(old)) = s.items.remove(i)
            {
                s.keyframes -= 1;
                s.dropped += 1;
                dropped = Some(old.seq);
            }
            s.keyframes += 1;
        }
        s.items.push_back(item);
        s.max_depth = s.max_depth.max(s.keyframes);
        drop(s);
        self.ready.notify_one();
        dropped
    }

    /// The next item; `None` once closed and empty.
    pub(super) fn pop(&self) -> Option<StageItem> {
        let mut s = self.lock();
        loop {
            if let Some(item) = s.items.pop_front() {
                if let StageItem::Keyframe(_) = item {
                    s.keyframes -= 1;
                }
                return Some(item);
            }
            if s.closed {
                return None;
            }
            s = self.ready.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    pub fn close(&self) {
        self.lock().closed = true;
        self.ready.notify_all();
    }

    /// Keyframes waiting now.
    pub fn depth(&self) -> usize {
        self.lock().keyframes
    }

    pub(super) fn figures(&self) -> (u64, usize) {
        let s = self.lock();
        (s.dropped, s.max_depth)
    }
}

/// A keyframe that has left the `verify` stage: it is settled once the graph has taken
/// `graph_inputs` inputs in all.
#[derive(Clone, Copy, Debug)]
pub struct Completion {
    pub seq: u64,
    pub graph_inputs: u64,
    pub enqueued: Instant,
}

/// Completed keyframes the graph has caught up with, removed from the front of `completions`.
pub fn settled(completions: &Mutex<VecDeque<Completion>>, graph_inputs: u64) -> Vec<Completion> {
    let mut q = completions.lock().unwrap_or_else(|p| p.into_inner());
    let mut out = Vec::new();
    while q.front().is_some_and(|c| c.graph_inputs <= graph_inputs) {
        out.extend(q.pop_front());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(seq: u64) -> StageItem {
        StageItem::Keyframe(KeyframeJob {
            seq,
            t_ns: seq as i64,
            world: WorldId(0),
            vio_session: 1,
            world_from_body: Isometry3::identity(),
            width: 1,
            height: 1,
            left: vec![0],
            right: vec![0],
            enqueued: Instant::now(),
        })
    }

    #[test]
    fn a_full_queue_drops_the_oldest_keyframe_and_keeps_world_markers() {
        let q = StageQueue::new(2);
        assert_eq!(q.push(job(1)), None);
        q.push(StageItem::NewWorld {
            world: WorldId(1),
            t_ns: 2,
            cause: NewWorldCause::Start,
        });
        assert_eq!(q.push(job(2)), None);
        assert_eq!(q.push(job(3)), Some(1), "oldest keyframe dropped");
        assert_eq!(q.depth(), 2);
        q.close();
        let order: Vec<String> = std::iter::from_fn(|| q.pop())
            .map(|i| match i {
                StageItem::Keyframe(j) => format!("kf{}", j.seq),
                StageItem::NewWorld { world, .. } => format!("{world}"),
            })
            .collect();
        assert_eq!(order, ["w1", "kf2", "kf3"]);
        assert_eq!(q.figures(), (1, 2));
    }
}
