//! The bus configuration: bit rates, payloads, error and drop rates, background load, the
//! sensor nodes and other ECUs' messages (a TOML file or a preset), and its validation:
//! every range checked, every ID unique and within the 11- or 29-bit space.

use super::frame::{BitTiming, CanId, fd_length};
use super::signal::{SensorFrameSpec, SignalCodec, Slot};
use crate::error::SimError;
use serde::{Deserialize, Serialize};

/// One sensor node's configuration.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NodeConfig {
    /// Name for reports.
    pub name: String,
    /// CAN ID of the node's first frame; frame `k` uses `id + k`.
    pub id: u32,
    /// Number of observation signals this node carries (consecutive, after the previous
    /// node's); 0 = an even share of what is left.
    #[serde(default)]
    pub signals: usize,
    /// Sampling phase after the tick boundary, in microseconds.
    #[serde(default)]
    pub phase_us: f64,
    /// Transmit mailboxes (hardware buffers); the rest waits in a software queue.
    #[serde(default = "default_mailboxes")]
    pub mailboxes: usize,
    /// FIFO mailbox mode (no reordering within the node); otherwise lowest ID first.
    #[serde(default)]
    pub fifo: bool,
    /// The node samples and sends every `period_ticks` control ticks (at ticks that are
    /// multiples of it). On the other ticks the controller holds the node's last received
    /// values (sample-and-hold); a tick on which no node sends delivers nothing.
    #[serde(default = "default_period")]
    pub period_ticks: u64,
    /// 29-bit identifiers for this node's frames (default: the bus's `extended_ids`).
    #[serde(default)]
    pub extended: Option<bool>,
    /// The node's frames and their signals when they come from a DBC file (otherwise the
    /// node packs its signals as `f32` into `payload_bytes` frames with IDs from `id`).
    #[serde(skip)]
    pub frames: Vec<SensorFrameSpec>,
}

fn default_mailboxes() -> usize {
    3
}

fn default_period() -> u64 {
    1
}

/// A bus configuration (TOML; every field has a default).
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct BusConfig {
    /// Nominal bit rate, bit/s (125k .. 1M).
    pub bitrate: f64,
    /// CAN FD frames.
    pub fd: bool,
    /// CAN FD data-phase bit rate, bit/s (with bit-rate switch).
    pub data_bitrate: f64,
    /// 29-bit identifiers.
    pub extended_ids: bool,
    /// Payload bytes per sensor frame (8 classic; up to 64 FD).
    pub payload_bytes: usize,
    /// Probability that any one bit is corrupted.
    pub bit_error_rate: f64,
    /// Probability that a received frame is lost anyway (receiver overrun).
    pub drop_probability: f64,
    /// Target load of background traffic, fraction of the bit rate.
    pub background_load: f64,
    /// Number of background messages sharing that load.
    pub background_messages: usize,
    /// Background release jitter, fraction of each message's period.
    pub background_jitter: f64,
    /// When, within a control period, the controller reads what has arrived (fraction).
    pub control_offset: f64,
    /// Sensor nodes. Absent from a TOML file: three nodes sharing the observation
    /// ([`default_sensor_nodes`], IDs 0x100, 0x140, 0x180); `nodes = []`: none (the bus
    /// carries only its other messages, e.g. `bus --obs 0`).
    pub nodes: Vec<NodeConfig>,
    /// Explicit periodic messages (other ECUs), in addition to `background_load`.
    pub messages: Vec<MessageConfig>,
    /// Messages of an imported DBC network that are not simulated (event-driven ones), for
    /// the report.
    #[serde(skip)]
    pub skipped: Vec<SkippedMessage>,
    /// Where the configuration came from (a DBC import says which file), for the report.
    #[serde(skip)]
    pub source: Option<String>,
}

/// What a periodic message's payload holds.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Payload {
    /// Fresh random bytes each instance.
    #[default]
    Random,
    /// All zero bytes.
    Zeros,
    /// Bytes chosen (greedily) to maximise bit stuffing: the worst case for timing.
    Worst,
}

/// A periodic message sent by another node.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MessageConfig {
    /// Name for reports.
    pub name: String,
    /// CAN ID.
    pub id: u32,
    /// Period, microseconds.
    pub period_us: f64,
    /// First release, microseconds.
    #[serde(default)]
    pub offset_us: f64,
    /// Release jitter (uniform 0..jitter), microseconds.
    #[serde(default)]
    pub jitter_us: f64,
    /// Payload bytes (0..=8 classic, CAN FD lengths up to 64).
    #[serde(default = "default_bytes")]
    pub bytes: usize,
    /// Payload content.
    #[serde(default)]
    pub payload: Payload,
    /// Deadline after each release, microseconds (default: the period, an implicit deadline).
    #[serde(default)]
    pub deadline_us: Option<f64>,
    /// 29-bit identifier (default: the bus's `extended_ids`).
    #[serde(default)]
    pub extended: Option<bool>,
    /// Sending node: messages with the same sender share one node (its mailboxes, error
    /// counter and bus-off); default: a node of its own, named after the message.
    #[serde(default)]
    pub sender: Option<String>,
}

impl MessageConfig {
    /// Its identifier on a bus with this default format.
    pub fn can_id(&self, extended_default: bool) -> CanId {
        CanId::new(self.id, self.extended.unwrap_or(extended_default))
    }
}

/// A message of an imported network that the simulation leaves out, and why.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct SkippedMessage {
    /// Message name.
    pub name: String,
    /// Identifier (`0x123`, or 8 hex digits when extended).
    pub id: String,
    /// Sending node.
    pub sender: String,
    /// Why it is not simulated.
    pub reason: String,
}

fn default_bytes() -> usize {
    8
}

impl Default for BusConfig {
    fn default() -> Self {
        BusConfig {
            bitrate: 500_000.0,
            fd: false,
            data_bitrate: 2_000_000.0,
            extended_ids: false,
            payload_bytes: 8,
            bit_error_rate: 0.0,
            drop_probability: 0.0,
            background_load: 0.0,
            background_messages: 12,
            background_jitter: 0.1,
            control_offset: 0.9,
            nodes: default_sensor_nodes(3, false),
            messages: Vec::new(),
            skipped: Vec::new(),
            source: None,
        }
    }
}

/// The default sensor nodes: three ECUs (`sensor0..2`, IDs 0x100, 0x140, 0x180, sampled
/// 0, 100 and 200 us after the tick) sharing the observation evenly, each with `mailboxes`
/// transmit mailboxes, in FIFO order if `fifo`.
pub fn default_sensor_nodes(mailboxes: usize, fifo: bool) -> Vec<NodeConfig> {
    (0..3)
        .map(|i| NodeConfig {
            name: format!("sensor{i}"),
            id: 0x100 + 0x40 * i as u32,
            signals: 0,
            phase_us: 100.0 * i as f64,
            mailboxes,
            fifo,
            period_ticks: 1,
            extended: None,
            frames: Vec::new(),
        })
        .collect()
}

/// Most background messages a bus may have (the set-up is quadratic in them).
pub const MAX_BACKGROUND_MESSAGES: usize = 512;
/// Most sensor nodes.
pub const MAX_NODES: usize = 64;
/// Longest sensor period in control ticks.
pub const MAX_PERIOD_TICKS: u64 = 1000;
/// Most signals one node can carry (the largest task observation is Walker2d's 17).
pub const MAX_SIGNALS: usize = 64;

/// What one sensor node carries: its observation signals and the frames they go in.
#[derive(Clone, Debug)]
pub struct SensorLayout {
    /// Observation components, ascending.
    pub signals: Vec<usize>,
    /// The node's frames, in send order.
    pub frames: Vec<SensorFrameSpec>,
}

impl BusConfig {
    /// [`validate`](Self::validate)s the config, then lays out an observation of `obs_len`
    /// signals on the sensor nodes, one [`SensorLayout`] per node in order: natively,
    /// consecutive `f32` signals, `payload_bytes / 4` to a frame with consecutive IDs from the
    /// node's `id` (a node's `signals` of them, or an equal share of what is left); a node
    /// with its own messages (a DBC network) carries what they map. Refused: no sensor node
    /// for a non-empty observation, or a component no node carries. Every check of a bus
    /// config is here or in `validate`; the bus itself refuses nothing.
    pub fn sensor_layout(&self, obs_len: usize) -> Result<Vec<SensorLayout>, SimError> {
        self.validate()?;
        if self.nodes.is_empty() && obs_len > 0 {
            return Err(SimError::BadBusConfig(format!(
                "bus config: `nodes = []` lists no sensor nodes, but the observation has {obs_len} signals to carry (list the sensor nodes, or analyse the other messages alone with `bus --obs 0`)"
            )));
        }
        let per = (self.payload_bytes / 4).max(1);
        let mut start = 0;
        let mut covered = vec![false; obs_len];
        let mut layouts = Vec::with_capacity(self.nodes.len());
        for (i, n) in self.nodes.iter().enumerate() {
            let layout = if n.frames.is_empty() {
                let left = obs_len.saturating_sub(start);
                if n.signals > left {
                    // More signals than the observation has left for this node: a config for
                    // another task, or a miscount; cutting it short would hide either.
                    return Err(SimError::BadBusConfig(format!(
                        "bus config: node `{}` declares {} signals, but the observation's {obs_len} leave {left} for it after the nodes before it (a config for another task?)",
                        crate::printable::escaped(&n.name),
                        n.signals
                    )));
                }
                let share =
                    if n.signals > 0 { n.signals } else { left.div_ceil(self.nodes.len() - i) };
                let signals: Vec<usize> = (start..start + share).collect();
                start += share;
                let ext = n.extended.unwrap_or(self.extended_ids);
                let frames = signals
                    .chunks(per)
                    .enumerate()
                    .map(|(k, chunk)| {
                        let len = chunk.len() * 4;
                        SensorFrameSpec {
                            name: format!("{}_{k}", n.name),
                            id: CanId::new(n.id + k as u32, ext),
                            bytes: if self.fd { fd_length(len).unwrap_or(64) } else { len },
                            slots: chunk
                                .iter()
                                .enumerate()
                                .map(|(j, &o)| Slot {
                                    obs: o,
                                    codec: SignalCodec::f32_at(format!("obs{o}"), 4 * j),
                                })
                                .collect(),
                            counter: None,
                        }
                    })
                    .collect();
                SensorLayout { signals, frames }
            } else {
                let mut signals: Vec<usize> =
                    n.frames.iter().flat_map(|f| f.slots.iter().map(|s| s.obs)).collect();
                signals.sort_unstable();
                signals.dedup();
                SensorLayout { signals, frames: n.frames.clone() }
            };
            for &o in &layout.signals {
                if let Some(c) = covered.get_mut(o) {
                    *c = true;
                }
            }
            layouts.push(layout);
        }
        if let Some(missing) = covered.iter().position(|c| !c) {
            let carried = covered.iter().filter(|c| **c).count();
            return Err(SimError::BadBusConfig(format!(
                "bus config: the sensor nodes carry {carried} signals, the observation has {obs_len} (component {missing} is carried by none)"
            )));
        }
        Ok(layouts)
    }

    /// Checks ranges; the error names the field.
    pub fn validate(&self) -> Result<(), SimError> {
        let bad = |m: String| Err(SimError::BadBusConfig(format!("bus config: {m}")));
        if !(10_000.0..=1_000_000.0).contains(&self.bitrate) {
            return bad(format!("bitrate {} outside 10k..1M", self.bitrate));
        }
        if self.fd && !(self.bitrate..=16_000_000.0).contains(&self.data_bitrate) {
            return bad(format!(
                "data_bitrate {} must be >= bitrate and <= 16M",
                self.data_bitrate
            ));
        }
        let max_payload = if self.fd { 64 } else { 8 };
        if self.payload_bytes < 4
            || self.payload_bytes > max_payload
            || !self.payload_bytes.is_multiple_of(4)
        {
            return bad(format!(
                "payload_bytes {} must be a multiple of 4 in 4..={max_payload}",
                self.payload_bytes
            ));
        }
        if self.fd && fd_length(self.payload_bytes) != Some(self.payload_bytes) {
            return bad(format!("payload_bytes {} is not a CAN FD length", self.payload_bytes));
        }
        for (name, v) in
            [("bit_error_rate", self.bit_error_rate), ("drop_probability", self.drop_probability)]
        {
            if !(0.0..=0.5).contains(&v) {
                return bad(format!("{name} {v} outside 0..0.5"));
            }
        }
        if !(0.0..0.98).contains(&self.background_load) {
            return bad(format!("background_load {} outside 0..0.98", self.background_load));
        }
        if !(0.0..1.0).contains(&self.control_offset) {
            return bad(format!("control_offset {} outside 0..1", self.control_offset));
        }
        if !(0.0..=1.0).contains(&self.background_jitter) {
            return bad(format!("background_jitter {} outside 0..1", self.background_jitter));
        }
        if self.background_messages > MAX_BACKGROUND_MESSAGES {
            return bad(format!(
                "background_messages {} is more than {MAX_BACKGROUND_MESSAGES}",
                self.background_messages
            ));
        }
        if self.nodes.len() > MAX_NODES {
            return bad(format!("{} sensor nodes is more than {MAX_NODES}", self.nodes.len()));
        }
        let id_max_of = |ext: bool| if ext { 0x1FFF_FFFF } else { 0x7FF };
        for n in &self.nodes {
            let ext = n.extended.unwrap_or(self.extended_ids);
            let id_max = id_max_of(ext);
            if (n.frames.is_empty() && n.id > id_max)
                || n.mailboxes == 0
                || !(n.phase_us >= 0.0 && n.phase_us.is_finite())
            {
                return bad(format!(
                    "node {}: id must be <= {id_max:#x}{}, mailboxes >= 1, phase_us >= 0",
                    n.name,
                    if ext { "" } else { " (set extended_ids = true for 29-bit IDs)" }
                ));
            }
            if n.period_ticks == 0 || n.period_ticks > MAX_PERIOD_TICKS {
                return bad(format!(
                    "node {}: period_ticks {} must be 1..={MAX_PERIOD_TICKS}",
                    n.name, n.period_ticks
                ));
            }
            if n.signals > MAX_SIGNALS {
                return bad(format!(
                    "node {}: signals {} is more than any task's observation ({MAX_SIGNALS})",
                    n.name, n.signals
                ));
            }
            for f in &n.frames {
                if f.bytes > max_payload || (self.fd && fd_length(f.bytes) != Some(f.bytes)) {
                    return bad(format!(
                        "node {}: message {} has {} bytes, which is not a {} frame length{}",
                        n.name,
                        f.name,
                        f.bytes,
                        if self.fd { "CAN FD" } else { "classic CAN" },
                        if self.fd { "" } else { " (set fd = true for CAN FD)" }
                    ));
                }
            }
        }
        // Arbitration needs every ID on the bus to be unique: a sensor node's frame k uses
        // id + k (or its DBC messages' IDs), explicit messages their own id. An 11-bit and a
        // 29-bit ID of the same value are different identifiers.
        let per = self.payload_bytes / 4;
        let mut ids: std::collections::BTreeMap<CanId, String> = std::collections::BTreeMap::new();
        let mut claim = |id: CanId, who: String| -> Result<(), SimError> {
            let id_max = id_max_of(id.extended);
            if id.id > id_max {
                return bad(format!("{who} uses id {:#x}, above {id_max:#x}", id.id));
            }
            match ids.insert(id, who.clone()) {
                Some(other) => bad(format!(
                    "{who} and {other} both use id {} (IDs must be unique on a bus)",
                    id.label()
                )),
                None => Ok(()),
            }
        };
        for n in &self.nodes {
            if !n.frames.is_empty() {
                for f in &n.frames {
                    claim(f.id, format!("node {} message {}", n.name, f.name))?;
                }
                continue;
            }
            let ext = n.extended.unwrap_or(self.extended_ids);
            let frames = if n.signals > 0 { n.signals.div_ceil(per.max(1)) } else { 1 };
            for k in 0..frames as u32 {
                claim(CanId::new(n.id + k, ext), format!("node {} frame {k}", n.name))?;
            }
        }
        let mut names: Vec<&str> = Vec::new();
        for m in &self.messages {
            // One check, one message: the field, its value and what it must be.
            if m.name.trim().is_empty() {
                return bad("a message has an empty name".into());
            }
            if names.contains(&m.name.as_str()) {
                return bad(format!("message {} is listed twice", m.name));
            }
            names.push(&m.name);
            if m.bytes > max_payload {
                return bad(format!(
                    "message {}: bytes = {} does not fit one frame (at most {max_payload})",
                    m.name, m.bytes
                ));
            }
            if !(m.period_us.is_finite() && m.period_us > 0.0) {
                return bad(format!(
                    "message {}: period_us = {} must be finite and > 0",
                    m.name, m.period_us
                ));
            }
            if !(m.offset_us.is_finite() && m.offset_us >= 0.0) {
                return bad(format!(
                    "message {}: offset_us = {} must be finite and >= 0 (a NaN offset never sends it)",
                    m.name, m.offset_us
                ));
            }
            if !(m.jitter_us.is_finite() && m.jitter_us >= 0.0) {
                return bad(format!(
                    "message {}: jitter_us = {} must be finite and >= 0",
                    m.name, m.jitter_us
                ));
            }
            if let Some(d) = m.deadline_us.filter(|d| !(d.is_finite() && *d > 0.0)) {
                return bad(format!(
                    "message {}: deadline_us = {d} must be finite and > 0",
                    m.name
                ));
            }
            // A message sent more often than its own frame takes on the wire could never be
            // sent at that rate: its queue would grow without end (a 1 us period once took
            // 5 GB for one episode).
            let id = m.can_id(self.extended_ids);
            let bytes = if self.fd { fd_length(m.bytes).unwrap_or(64) } else { m.bytes };
            let timing = self.timing();
            // 0x55 stuffs no data bit: the frame's shortest time with this ID and length.
            let frame_us = timing.seconds(timing.frame_bits(id, &vec![0x55; bytes])) * 1e6;
            if m.period_us < frame_us {
                return bad(format!(
                    "message {}: period_us = {} is shorter than its own frame ({frame_us:.1} us at {} bit/s): it could never be sent that often",
                    m.name, m.period_us, self.bitrate
                ));
            }
            claim(id, format!("message {}", m.name))?;
        }
        Ok(())
    }

    /// How this bus times its frames ([`BitTiming::frame_bits`], [`BitTiming::seconds`]).
    pub fn timing(&self) -> BitTiming {
        BitTiming { fd: self.fd, nominal_rate: self.bitrate, data_rate: self.data_bitrate }
    }
}
