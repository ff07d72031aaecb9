//! A seeded discrete-event simulation of one CAN bus on a virtual clock.
//!
//! Sensor nodes split each observation into frames (4-byte `f32` signals, classic 8-byte or
//! CAN FD payloads) with consecutive IDs from the node's base ID. Background nodes send
//! periodic frames (with release jitter) chosen to reach a target bus load. Whenever the bus
//! goes idle, every node presents one frame from its transmit mailboxes (the lowest ID, or the
//! oldest in FIFO mode) and the lowest ID wins arbitration; transmission is non-preemptive.
//! Frame times are exact to the bit (data-dependent stuffing, see [`super::frame`]). Bit
//! errors destroy a frame at a random bit, cost an error frame, and the frame re-arbitrates;
//! the transmit error counter (+8 per error, -1 per success) drives bus-off (128 x 11
//! recessive bits, then the node rejoins with empty mailboxes). A received frame can still
//! be dropped (controller overrun) with a set probability. An observation is delivered when
//! all its frames have arrived.

pub use super::config::{
    BusConfig, MAX_BACKGROUND_MESSAGES, MAX_NODES, MAX_PERIOD_TICKS, MAX_SIGNALS, MessageConfig,
    NodeConfig, Payload,
};
use super::frame::fd_length;
use crate::error::SimError;
use crate::rng::SimRng;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};

/// A beam search for the payload with the most stuff bits for this ID and length: the worst
/// case for timing that real data can reach (the Davis formula is an upper bound on it).
pub fn worst_payload(config: &BusConfig, id: u32, len: usize) -> Vec<u8> {
    const BEAM: usize = 48;
    let mut beam: Vec<Vec<u8>> = vec![Vec::new()];
    for _ in 0..len {
        let mut next: Vec<(u32, Vec<u8>)> = Vec::with_capacity(beam.len() * 256);
        for prefix in &beam {
            for v in 0..=255u8 {
                let mut cand = prefix.clone();
                cand.push(v);
                // Score the stuffing of the bits so far (SOF .. this byte), without the CRC,
                // which depends on bytes not chosen yet.
                let score = if config.fd {
                    config.frame_bits(id, &cand).stuff
                } else {
                    let bits = super::frame::classic_stuffable_bits(id, config.extended_ids, &cand);
                    super::frame::stuff_count(&bits[..bits.len() - 15])
                };
                next.push((score, cand));
            }
        }
        next.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.cmp(&b.1)));
        next.truncate(BEAM);
        beam = next.into_iter().map(|(_, p)| p).collect();
    }
    // The DLC differs for prefixes, so rank the complete candidates again.
    beam.into_iter()
        .max_by_key(|p| (config.frame_bits(id, p).stuff, std::cmp::Reverse(p.clone())))
        .unwrap_or_default()
}

/// Period multipliers of the background messages (cycled): a mix of fast and slow messages,
/// as on a vehicle bus, so that their phasing does not repeat every few control ticks.
const BACKGROUND_MULTIPLIERS: [f64; 6] = [1.0, 2.0, 5.0, 10.0, 20.0, 50.0];

/// The period of background message `k`: message `k` gets a load share proportional to
/// `1 / multiplier`, the shares sum to `background_load`.
pub fn background_period(config: &BusConfig, k: usize) -> f64 {
    let m = config.background_messages.max(1);
    let mult = |i: usize| BACKGROUND_MULTIPLIERS[i % BACKGROUND_MULTIPLIERS.len()];
    let weight_sum: f64 = (0..m).map(|i| 1.0 / mult(i)).sum();
    let share = config.background_load * (1.0 / mult(k)) / weight_sum;
    let frame = config.seconds(config.frame_bits(0x2AA, &[0x55; 8]));
    frame / share
}

/// Where a frame came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Source {
    Sensor { tick: u64, index: usize },
    Background,
}

#[derive(Clone, Debug)]
struct TxFrame {
    id: u32,
    bytes: Vec<u8>,
    release: f64,
    source: Source,
    /// Emission order within the node (for reordering statistics).
    seq: u64,
}

#[derive(Clone, Debug)]
struct Node {
    name: String,
    queue: VecDeque<TxFrame>,
    mailboxes: Vec<TxFrame>,
    capacity: usize,
    fifo: bool,
    tec: u32,
    bus_off_until: f64,
    /// Per-node figures for the report.
    stats: NodeStats,
    /// For sensor nodes: signal range; for background nodes: the message.
    signals: std::ops::Range<usize>,
    background: Option<Background>,
    next_seq: u64,
    last_rx_seq: Option<u64>,
}

#[derive(Clone, Debug)]
struct Background {
    id: u32,
    period: f64,
    jitter: f64,
    next_nominal: f64,
    next_release: f64,
    bytes: usize,
    payload: Payload,
    worst: Vec<u8>,
}

impl Node {
    fn new(
        name: String,
        capacity: usize,
        fifo: bool,
        signals: std::ops::Range<usize>,
        background: Option<Background>,
    ) -> Node {
        Node {
            stats: NodeStats { name: name.clone(), ..NodeStats::default() },
            name,
            queue: VecDeque::new(),
            mailboxes: Vec::new(),
            capacity,
            fifo,
            tec: 0,
            bus_off_until: 0.0,
            signals,
            background,
            next_seq: 0,
            last_rx_seq: None,
        }
    }

    /// Index of the mailbox this node offers to arbitration.
    fn presented(&self) -> Option<usize> {
        if self.fifo {
            (0..self.mailboxes.len()).min_by_key(|i| self.mailboxes[*i].seq)
        } else {
            (0..self.mailboxes.len())
                .min_by_key(|i| (self.mailboxes[*i].id, self.mailboxes[*i].seq))
        }
    }
}

/// Per-message statistics (one CAN ID).
#[derive(Clone, Debug, Default, Serialize)]
pub struct MessageStats {
    /// CAN ID.
    pub id: u32,
    /// Sending node.
    pub node: String,
    /// Frames received.
    pub frames: u64,
    /// Response times (release to end of successful transmission), seconds.
    #[serde(skip)]
    pub response: Vec<f64>,
}

/// One node's figures: what it sent, the errors its frames met, its error counter.
#[derive(Clone, Debug, Default, Serialize, PartialEq)]
pub struct NodeStats {
    /// Node name.
    pub name: String,
    /// Frames it sent successfully.
    pub frames_ok: u64,
    /// Its transmissions destroyed by a bit error (each cost an error frame).
    pub errors: u64,
    /// Times it went bus-off.
    pub bus_off_events: u64,
    /// The highest its transmit error counter reached.
    pub max_tec: u32,
    /// Its transmit error counter at the end.
    pub tec: u32,
}

/// A message the bus can carry: its ID, sending node, and whether it is a sensor frame.
#[derive(Clone, Debug, PartialEq)]
pub struct ConfiguredMessage {
    /// CAN ID.
    pub id: u32,
    /// Sending node.
    pub node: String,
    /// A sensor node's frame (released every control period it sends).
    pub sensor: bool,
}

/// Bus-wide counters.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BusCounters {
    /// Frames sent successfully.
    pub frames_ok: u64,
    /// Error frames (corrupted transmissions).
    pub errors: u64,
    /// Frames received but dropped (overrun).
    pub dropped: u64,
    /// Frames discarded when a node went bus-off.
    pub bus_off_discarded: u64,
    /// Bus-off events.
    pub bus_off_events: u64,
    /// Frames received out of their node's emission order.
    pub reordered_frames: u64,
    /// Seconds the bus was busy.
    pub busy_seconds: f64,
    /// Stuff bits sent.
    pub stuff_bits: u64,
}

/// A complete observation delivered to the controller.
#[derive(Clone, Debug, PartialEq)]
pub struct Delivery {
    /// Emission tick.
    pub tick: u64,
    /// Time its last frame arrived, seconds.
    pub time: f64,
    /// The signals, as decoded from the frames.
    pub obs: Vec<f32>,
}

#[derive(Clone, Debug)]
struct Assembly {
    frames_left: usize,
    obs: Vec<f32>,
    broken: bool,
    /// Signals carried by this tick's frames; the others are filled from the held values.
    sent: Vec<bool>,
}

/// The simulated bus.
pub struct CanBus {
    config: BusConfig,
    nodes: Vec<Node>,
    sensor_nodes: usize,
    now: f64,
    rng: SimRng,
    assembly: BTreeMap<u64, Assembly>,
    ready: Vec<Delivery>,
    obs_len: usize,
    /// The latest received value of every signal, and the tick it was emitted at.
    held: Vec<(u64, f32)>,
    stats: BTreeMap<u32, MessageStats>,
    counters: BusCounters,
}

impl CanBus {
    /// A bus carrying observations of `obs_len` signals, seeded by `seed`.
    pub fn new(config: BusConfig, obs_len: usize, seed: u64) -> Result<CanBus, SimError> {
        config.validate()?;
        let mut rng = SimRng::new(seed, 0xB05);
        let mut node_cfgs = config.nodes.clone();
        if node_cfgs.is_empty() {
            node_cfgs = (0..3)
                .map(|i| NodeConfig {
                    name: format!("sensor{i}"),
                    id: 0x100 + 0x40 * i as u32,
                    signals: 0,
                    phase_us: 100.0 * i as f64,
                    mailboxes: 3,
                    fifo: false,
                    period_ticks: 1,
                })
                .collect();
        }
        let mut nodes = Vec::new();
        let mut start = 0;
        for (i, n) in node_cfgs.iter().enumerate() {
            let left = obs_len.saturating_sub(start);
            let share = if n.signals > 0 {
                n.signals.min(left)
            } else {
                left.div_ceil(node_cfgs.len() - i)
            };
            nodes.push(Node::new(n.name.clone(), n.mailboxes, n.fifo, start..start + share, None));
            start += share;
        }
        if start < obs_len {
            return Err(SimError::BadInput(format!(
                "bus config: the sensor nodes carry {start} signals, the observation has {obs_len}"
            )));
        }
        let sensor_nodes = nodes.len();
        // Background messages: IDs spread over the ID space (some above, some below the
        // sensors in priority), 8-byte payloads, periods sized to the target load.
        let m = config.background_messages;
        if config.background_load > 0.0 && m > 0 {
            let id_max = if config.extended_ids { 0x1FFF_FFFF } else { 0x7FF };
            for k in 0..m {
                let period = background_period(&config, k);
                let id = ((k as u64 * 2 + 1) * id_max as u64 / (2 * m as u64)) as u32;
                let offset = rng.range(0.0, period);
                nodes.push(Node::new(
                    format!("bg{k}"),
                    1,
                    true,
                    0..0,
                    Some(Background {
                        id,
                        period,
                        jitter: config.background_jitter * period,
                        next_nominal: offset,
                        next_release: offset,
                        bytes: 8,
                        payload: Payload::Random,
                        worst: Vec::new(),
                    }),
                ));
            }
        }
        for msg in &config.messages {
            if msg.period_us <= 0.0 || msg.bytes > if config.fd { 64 } else { 8 } {
                return Err(SimError::BadInput(format!(
                    "bus config: message {}: period_us must be > 0 and bytes fit one frame",
                    msg.name
                )));
            }
            let bytes = if config.fd { fd_length(msg.bytes).unwrap_or(64) } else { msg.bytes };
            nodes.push(Node::new(
                msg.name.clone(),
                1,
                true,
                0..0,
                Some(Background {
                    id: msg.id,
                    period: msg.period_us * 1e-6,
                    jitter: msg.jitter_us * 1e-6,
                    next_nominal: msg.offset_us * 1e-6,
                    next_release: msg.offset_us * 1e-6,
                    bytes,
                    payload: msg.payload,
                    worst: worst_payload(&config, msg.id, bytes),
                }),
            ));
        }
        Ok(CanBus {
            config,
            nodes,
            sensor_nodes,
            now: 0.0,
            rng,
            assembly: BTreeMap::new(),
            ready: Vec::new(),
            obs_len,
            held: vec![(0, 0.0); obs_len],
            stats: BTreeMap::new(),
            counters: BusCounters::default(),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &BusConfig {
        &self.config
    }

    /// The bus clock, seconds.
    pub fn now(&self) -> f64 {
        self.now
    }

    /// Frames per observation.
    pub fn frames_per_observation(&self) -> usize {
        let per = self.config.payload_bytes / 4;
        self.nodes[..self.sensor_nodes].iter().map(|n| n.signals.len().div_ceil(per)).sum()
    }

    /// Queues observation `tick`, sampled at `time` (seconds; each node adds its phase).
    pub fn emit(&mut self, tick: u64, time: f64, obs: &[f32]) {
        let per = self.config.payload_bytes / 4;
        let period = |ni: usize| self.config.nodes.get(ni).map_or(1, |n| n.period_ticks.max(1));
        let scheduled: Vec<bool> =
            (0..self.sensor_nodes).map(|ni| tick.is_multiple_of(period(ni))).collect();
        let frames: usize = self.nodes[..self.sensor_nodes]
            .iter()
            .zip(&scheduled)
            .filter(|(_, s)| **s)
            .map(|(n, _)| n.signals.len().div_ceil(per))
            .sum();
        let mut sent = vec![false; self.obs_len];
        for (n, s) in self.nodes[..self.sensor_nodes].iter().zip(&scheduled) {
            if *s {
                sent[n.signals.clone()].iter_mut().for_each(|v| *v = true);
            }
        }
        if frames > 0 {
            self.assembly.insert(
                tick,
                Assembly { frames_left: frames, obs: vec![0.0; self.obs_len], broken: false, sent },
            );
        }
        let phases: Vec<f64> = {
            let cfg = &self.config.nodes;
            (0..self.sensor_nodes)
                .map(|i| cfg.get(i).map_or(100e-6 * i as f64, |n| n.phase_us * 1e-6))
                .collect()
        };
        // Frame numbers run over every node's frames, sent or not, so that a number always
        // names the same signals.
        let mut index = 0;
        for (ni, node) in self.nodes[..self.sensor_nodes].iter_mut().enumerate() {
            let base = self.config.nodes.get(ni).map_or(0x100 + 0x40 * ni as u32, |n| n.id);
            let signals = node.signals.clone();
            for (k, chunk) in obs.get(signals).unwrap_or(&[]).chunks(per).enumerate() {
                if !scheduled[ni] {
                    index += 1;
                    continue;
                }
                let mut bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
                if self.config.fd {
                    bytes.resize(fd_length(bytes.len()).unwrap_or(64), 0);
                }
                let seq = node.next_seq;
                node.next_seq += 1;
                node.queue.push_back(TxFrame {
                    id: base + k as u32,
                    bytes,
                    release: time + phases[ni],
                    source: Source::Sensor { tick, index },
                    seq,
                });
                index += 1;
            }
        }
    }

    /// Forgets every queued sensor frame and partial observation (episode reset). The bus
    /// clock and background traffic go on.
    pub fn clear_sensors(&mut self) {
        for n in &mut self.nodes[..self.sensor_nodes] {
            n.queue.clear();
            n.mailboxes.clear();
            n.last_rx_seq = None;
        }
        self.assembly.clear();
        self.ready.clear();
        self.held.iter_mut().for_each(|h| *h = (0, 0.0));
    }

    fn release_due(&mut self) {
        let now = self.now;
        for node in &mut self.nodes {
            if let Some(bg) = &mut node.background {
                while bg.next_release <= now {
                    let seq = node.next_seq;
                    node.next_seq += 1;
                    let bytes: Vec<u8> = match bg.payload {
                        Payload::Random => {
                            (0..bg.bytes).map(|_| self.rng.next_u64() as u8).collect()
                        }
                        Payload::Zeros => vec![0; bg.bytes],
                        Payload::Worst => bg.worst.clone(),
                    };
                    node.queue.push_back(TxFrame {
                        id: bg.id,
                        bytes,
                        release: bg.next_release,
                        source: Source::Background,
                        seq,
                    });
                    bg.next_nominal += bg.period;
                    bg.next_release = bg.next_nominal + self.rng.range(0.0, bg.jitter.max(0.0));
                }
            }
            if node.bus_off_until <= now {
                // Only frames released by now may enter the mailboxes.
                while node.mailboxes.len() < node.capacity {
                    match node.queue.front() {
                        Some(f) if f.release <= now => {
                            let f = node.queue.pop_front().expect("front exists");
                            node.mailboxes.push(f);
                        }
                        _ => break,
                    }
                }
            }
        }
    }

    fn next_event(&self) -> f64 {
        let mut t = f64::INFINITY;
        for n in &self.nodes {
            if let Some(bg) = &n.background {
                t = t.min(bg.next_release);
            }
            if let Some(f) = n.queue.front() {
                t = t.min(f.release.max(n.bus_off_until));
            }
        }
        t
    }

    /// Runs the bus until `until` (seconds) and returns the observations completed by then,
    /// in completion order.
    pub fn advance_to(&mut self, until: f64) -> Vec<Delivery> {
        while self.now < until {
            self.release_due();
            let winner = self
                .nodes
                .iter()
                .enumerate()
                .filter(|(_, n)| n.bus_off_until <= self.now)
                .filter_map(|(i, n)| n.presented().map(|m| (n.mailboxes[m].id, i, m)))
                .min();
            let Some((_, ni, mi)) = winner else {
                let next = self.next_event();
                if next >= until {
                    self.now = until;
                    break;
                }
                self.now = next.max(self.now);
                continue;
            };
            self.transmit(ni, mi);
        }
        let (done, later): (Vec<Delivery>, Vec<Delivery>) =
            self.ready.drain(..).partition(|d| d.time <= until);
        self.ready = later;
        done
    }

    fn transmit(&mut self, ni: usize, mi: usize) {
        let frame = self.nodes[ni].mailboxes[mi].clone();
        let bits = self.config.frame_bits(frame.id, &frame.bytes);
        let total_bits = bits.nominal + bits.data;
        let duration = self.config.seconds(bits);
        let p_err = 1.0 - (1.0 - self.config.bit_error_rate).powi(total_bits as i32);
        let start = self.now;
        if self.config.bit_error_rate > 0.0 && self.rng.chance(p_err) {
            // Destroyed at a random bit; then a 6-bit error flag, up to 6 echo bits, 8-bit
            // delimiter and 3 bits of interframe space at the nominal rate.
            let at = self.rng.range(0.0, 1.0) * duration;
            let elapsed = at + 23.0 / self.config.bitrate;
            self.now = start + elapsed;
            self.counters.busy_seconds += elapsed;
            self.counters.errors += 1;
            let node = &mut self.nodes[ni];
            node.tec += 8;
            node.stats.errors += 1;
            node.stats.max_tec = node.stats.max_tec.max(node.tec);
            if node.tec > 255 {
                // Bus-off: discard everything, rejoin after 128 x 11 recessive bits.
                self.counters.bus_off_events += 1;
                node.stats.bus_off_events += 1;
                let lost: Vec<TxFrame> =
                    node.mailboxes.drain(..).chain(node.queue.drain(..)).collect();
                node.tec = 0;
                node.bus_off_until = self.now + 128.0 * 11.0 / self.config.bitrate;
                for f in lost {
                    self.counters.bus_off_discarded += 1;
                    self.break_observation(f.source);
                }
            }
            return;
        }
        self.now = start + duration;
        self.counters.busy_seconds += duration;
        self.counters.frames_ok += 1;
        self.counters.stuff_bits += bits.stuff as u64;
        let node = &mut self.nodes[ni];
        node.tec = node.tec.saturating_sub(1);
        node.stats.frames_ok += 1;
        node.mailboxes.swap_remove(mi);
        if node.last_rx_seq.is_some_and(|s| frame.seq < s) {
            self.counters.reordered_frames += 1;
        }
        node.last_rx_seq = Some(node.last_rx_seq.map_or(frame.seq, |s| s.max(frame.seq)));
        let name = node.name.clone();
        let st = self.stats.entry(frame.id).or_insert_with(|| MessageStats {
            id: frame.id,
            node: name,
            ..Default::default()
        });
        st.frames += 1;
        st.response.push(self.now - frame.release);
        if self.config.drop_probability > 0.0 && self.rng.chance(self.config.drop_probability) {
            self.counters.dropped += 1;
            self.break_observation(frame.source);
            return;
        }
        if let Source::Sensor { tick, index } = frame.source {
            let per = self.config.payload_bytes / 4;
            let now = self.now;
            // Frame `index` carries signals start..start+per of the observation.
            let start = self.frame_signal_start(index);
            for (j, chunk) in frame.bytes.chunks_exact(4).take(per).enumerate() {
                let v = f32::from_le_bytes([chunk[0], chunk[1], chunk[2], chunk[3]]);
                if let Some(h) = self.held.get_mut(start + j)
                    && h.0 <= tick
                {
                    *h = (tick, v);
                }
                if let Some(a) = self.assembly.get_mut(&tick)
                    && let Some(x) = a.obs.get_mut(start + j)
                {
                    *x = v;
                }
            }
            if let Some(a) = self.assembly.get_mut(&tick) {
                a.frames_left -= 1;
                if a.frames_left == 0 {
                    let mut a = self.assembly.remove(&tick).expect("present");
                    if !a.broken {
                        // Signals of nodes that did not send this tick: the held values.
                        for ((x, sent), h) in a.obs.iter_mut().zip(&a.sent).zip(&self.held) {
                            if !sent {
                                *x = h.1;
                            }
                        }
                        self.ready.push(Delivery { tick, time: now, obs: a.obs });
                    }
                }
            }
        }
    }

    /// First signal of sensor frame number `index` (frames are numbered across nodes).
    fn frame_signal_start(&self, mut index: usize) -> usize {
        let per = self.config.payload_bytes / 4;
        for n in &self.nodes[..self.sensor_nodes] {
            let frames = n.signals.len().div_ceil(per);
            if index < frames {
                return n.signals.start + index * per;
            }
            index -= frames;
        }
        usize::MAX
    }

    fn break_observation(&mut self, source: Source) {
        if let Source::Sensor { tick, .. } = source
            && let Some(a) = self.assembly.get_mut(&tick)
        {
            a.broken = true;
            a.frames_left -= 1;
            if a.frames_left == 0 {
                self.assembly.remove(&tick);
            }
        }
    }

    /// Per-message statistics so far, by ID.
    pub fn message_stats(&self) -> Vec<MessageStats> {
        self.stats.values().cloned().collect()
    }

    /// Every node's figures so far (sensor nodes first, then background, then messages).
    pub fn node_stats(&self) -> Vec<NodeStats> {
        self.nodes.iter().map(|n| NodeStats { tec: n.tec, ..n.stats.clone() }).collect()
    }

    /// Every message the configuration can put on the bus, by ID, whether or not one has got
    /// through (a starved message has none).
    pub fn configured_messages(&self) -> Vec<ConfiguredMessage> {
        let per = (self.config.payload_bytes / 4).max(1);
        let mut out = Vec::new();
        for (ni, node) in self.nodes.iter().enumerate() {
            if ni < self.sensor_nodes {
                let base = self.config.nodes.get(ni).map_or(0x100 + 0x40 * ni as u32, |n| n.id);
                for k in 0..node.signals.len().div_ceil(per) as u32 {
                    out.push(ConfiguredMessage {
                        id: base + k,
                        node: node.name.clone(),
                        sensor: true,
                    });
                }
            } else if let Some(bg) = &node.background {
                out.push(ConfiguredMessage { id: bg.id, node: node.name.clone(), sensor: false });
            }
        }
        out.sort_by_key(|m| m.id);
        out
    }

    /// Bus-wide counters so far.
    pub fn counters(&self) -> &BusCounters {
        &self.counters
    }

    /// Observations whose frames are still on their way (emission ticks).
    pub fn pending_ticks(&self) -> Vec<u64> {
        self.assembly.keys().copied().collect()
    }
}
