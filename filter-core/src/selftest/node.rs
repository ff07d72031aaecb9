//! A scripted CAN scenario for a [`Node`]: the frames a bus would hand the receive interrupt,
//! tick by tick, through the [`RxQueue`] into the node, with a checksum of everything the
//! node decided (each arrival's outcome, every frame it sent, the action's bits).
//!
//! The same code runs on the host and in the QEMU firmware, on the CAN node's own signal
//! table (`filter-core/can-node/src/signals.rs`): equal checksums show that the device's
//! queue, counter unwrap, assembly, decode, filter, actor and encode agree with the host bit
//! for bit. The script, per sensor message and emission tick: the signals encoded from
//! smooth values ([`script_obs`](super::script_obs)) with the message's rolling counter; 3%
//! lost; the tick's delay uniform on `0..=D+2` (the top two past the window) plus 0 or 1
//! tick of its own per message; 8% sent twice; the tick's frames in a hashed order; every 17th tick a frame of an unknown identifier, every
//! 23rd a sensor frame cut short, every 29th one whose counter names a tick not yet reached;
//! a bus-off burst (no frame in ticks `[90, 96)` of every 100) and, at tick 150, a flood of
//! repeated frames that overflows the queue. Over more than 256 ticks the 8-bit counters
//! wrap.

use crate::can::{
    ActuatorMessage, Arrival, Node, NodeError, Outgoing, Received, RxQueue, SensorMessage,
};
use crate::crc32::Crc32;
use crate::dims::{ModelDims, Vector};
use crate::filter::FilterConfig;
use crate::model::Model;
use crate::rng::{Stream, hash};

/// Ticks of the firmware's CAN-node run (past the 8-bit counters' wrap at 256).
pub const NODE_SCRIPT_TICKS: u64 = 300;
/// Seed of the firmware's CAN-node run.
pub const NODE_SCRIPT_SEED: u64 = 11;
/// Most frames the script delivers in one tick (the rest of a tick's list is cut).
const MAX_TICK_FRAMES: usize = 160;

/// What a scripted node run did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NodeRunSummary {
    /// Ticks run.
    pub ticks: u64,
    /// Frames the script offered the queue.
    pub offered: u32,
    /// Frames the full queue dropped.
    pub dropped: u32,
    /// Observations fused by the filter.
    pub fused: u32,
    /// Observations the filter refused.
    pub refused: u32,
    /// The latest emission tick fused (past 255: the counters wrapped).
    pub last_fused: u64,
    /// Frames sent (actuator and status).
    pub sent: u32,
    /// The node's last status frame payload ([`Node::status`]).
    pub status: [u8; 8],
    /// The checksum of every outcome, frame and action.
    pub checksum: u32,
}

/// Runs the script for `ticks` ticks on a node of `model` with the table's `sensors` and
/// `actuators`, a receive queue of `QUEUE` frames and the filter's `config`.
#[allow(clippy::too_many_arguments)]
pub fn run_node_script<
    M: ModelDims,
    const D: usize,
    const OBS: usize,
    const PENDING: usize,
    const QUEUE: usize,
>(
    model: &Model<'_, M>,
    config: FilterConfig,
    sensors: &'static [SensorMessage],
    actuators: &'static [ActuatorMessage],
    status_id: (u32, bool),
    ticks: u64,
    seed: u64,
) -> Result<NodeRunSummary, NodeError> {
    let mut node = Node::<M, D, OBS, PENDING>::new(model, config, sensors, actuators, status_id)?;
    let mut queue = RxQueue::<QUEUE>::new();
    let mut crc = Crc32::new();
    let mut summary = NodeRunSummary::default();
    let mut out = [Outgoing { id: 0, extended: false, len: 0, data: [0; 8] }; 8];
    for now in 0..ticks {
        let mut frames = [(0u64, Received::new(0, false, &[])); MAX_TICK_FRAMES];
        let n = tick_frames::<M, D>(seed, sensors, now, &mut frames);
        let frames = frames.get_mut(..n).unwrap_or(&mut []);
        // The tick's arrival order: by a hash of each frame's place (ties keep list order).
        frames.sort_unstable_by_key(|(key, _)| *key);
        for (_, f) in frames.iter() {
            summary.offered += 1;
            queue.push(*f);
        }
        while let Some(f) = queue.pop() {
            let (code, tick) = match node.receive(f.id, f.extended, f.payload()) {
                Arrival::Pending => (0u8, 0),
                Arrival::Fused(t) => {
                    summary.fused += 1;
                    summary.last_fused = summary.last_fused.max(t);
                    (1, t)
                }
                Arrival::Refused(t) => {
                    summary.refused += 1;
                    (2, t)
                }
            };
            crc.update(&[code]);
            crc.update(&tick.to_le_bytes());
        }
        let (action, sent) = node.tick(&mut out)?;
        crc.update_f32(action.as_slice());
        for o in out.iter().take(sent) {
            crc.update(&o.id.to_le_bytes());
            crc.update(&[u8::from(o.extended), o.len]);
            crc.update(&o.data);
        }
        summary.sent += sent as u32;
    }
    summary.ticks = ticks;
    summary.status = node.status();
    summary.dropped = queue.dropped();
    summary.checksum = crc.finish();
    Ok(summary)
}

/// The frames delivered at `now`, each with its ordering key, into `out`; returns how many.
fn tick_frames<M: ModelDims, const D: usize>(
    seed: u64,
    sensors: &'static [SensorMessage],
    now: u64,
    out: &mut [(u64, Received)],
) -> usize {
    let mut n = 0;
    let mut put = |key: u64, f: Received| {
        if let Some(slot) = out.get_mut(n) {
            *slot = (key, f);
            n += 1;
        }
    };
    if (90..96).contains(&(now % 100)) {
        return 0; // bus-off: nothing arrives
    }
    let h = |tick: u64, m: usize, what: u32| hash(seed, Stream::User, tick, what, m as u32);
    let window = D as u64 + 3;
    for emitted in now.saturating_sub(window)..=now {
        let obs = super::script_obs::<M>(seed, emitted);
        for (m, msg) in sensors.iter().enumerate() {
            if h(emitted, m, 20) % 100 < 3 {
                continue; // lost
            }
            let at = emitted + (h(emitted, 0, 21) >> 8) % window + h(emitted, m, 24) % 2;
            let twice = h(emitted, m, 22) % 100 < 8;
            if at == now || (twice && at + 1 == now) {
                let frame = sensor_frame(msg, obs.as_slice(), emitted);
                put(h(emitted, m, 23 + u32::from(at != now)), frame);
            }
        }
    }
    let first = sensors.first();
    if now % 17 == 5 {
        put(h(now, 0, 30), Received::new(0x7FF, false, &[1, 2, 3, 4, 5, 6, 7, 8]));
    }
    if let (0, Some(msg)) = (now % 23, first) {
        let f = sensor_frame(msg, super::script_obs::<M>(seed, now).as_slice(), now);
        put(h(now, 0, 31), Received::new(f.id, f.extended, f.payload().get(..3).unwrap_or(&[])));
    }
    if let (7, Some(msg)) = (now % 29, first) {
        put(
            h(now, 0, 32),
            sensor_frame(msg, super::script_obs::<M>(seed, now + 3).as_slice(), now + 3),
        );
    }
    if let (150, Some(msg)) = (now, first) {
        let f = sensor_frame(msg, super::script_obs::<M>(seed, now).as_slice(), now);
        for k in 0..80 {
            put(h(now, k, 33), f);
        }
    }
    n
}

/// The frame of `msg` for the observation `obs` emitted at `tick`: each signal encoded, the
/// counter at `tick` modulo its range.
fn sensor_frame(msg: &SensorMessage, obs: &[f32], tick: u64) -> Received {
    let mut data = [0u8; 8];
    for (i, s) in msg.signals {
        let v = obs.get(usize::from(*i)).copied().unwrap_or(0.0);
        s.encode(f64::from(v), &mut data);
    }
    if let Some(c) = msg.counter {
        let mask = if c.size >= 64 { u64::MAX } else { (1u64 << c.size) - 1 };
        c.put_raw(tick & mask, &mut data);
    }
    let len = usize::from(msg.bytes).min(8);
    Received::new(msg.id, msg.extended, data.get(..len).unwrap_or(&data))
}
