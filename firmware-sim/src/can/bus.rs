//! A seeded discrete-event simulation of one CAN bus on a virtual clock.
//!
//! Sensor nodes split each observation into frames: natively 4-byte `f32` signals in classic
//! 8-byte or CAN FD payloads with consecutive IDs from the node's base ID, or, for a DBC
//! network ([`super::dbc`]), the DBC's messages with the signals encoded as it says
//! ([`super::signal`]). Identifiers may be 11-bit or 29-bit per message; arbitration orders
//! them by the bits on the wire ([`CanId`]). Background nodes send
//! periodic frames (with release jitter) chosen to reach a target bus load. Whenever the bus
//! goes idle, every node presents one frame from its transmit mailboxes (the lowest ID, or the
//! oldest in FIFO mode) and the lowest ID wins arbitration; transmission is non-preemptive.
//! Frame times are exact to the bit (data-dependent stuffing, see [`super::frame`]). Bit
//! errors destroy a frame at a random bit, cost an error frame, and the frame re-arbitrates;
//! the transmit error counter (+8 per error, -1 per success) drives bus-off (128 x 11
//! recessive bits, then the node rejoins with empty mailboxes). A received frame can still
//! be dropped (controller overrun) with a set probability. A node's software transmit queue
//! holds at most [`TX_QUEUE_FRAMES`] frames (a driver's ring): a frame released into a full
//! queue is refused and counted, so a saturated bus costs bounded memory whatever its
//! load. An observation is delivered when all its frames have arrived.

pub use super::config::{
    BusConfig, MAX_BACKGROUND_MESSAGES, MAX_NODES, MAX_PERIOD_TICKS, MAX_SIGNALS, MessageConfig,
    NodeConfig, Payload, SkippedMessage,
};
pub use super::frame::CanId;
use super::frame::fd_length;
use super::signal::SensorFrameSpec;
use crate::error::SimError;
use crate::rng::SimRng;
use serde::Serialize;
use std::collections::{BTreeMap, VecDeque};

/// A beam search for the payload with the most stuff bits for this ID and length: the worst
/// case for timing that real data can reach (the Davis formula is an upper bound on it).
pub fn worst_payload(config: &BusConfig, id: CanId, len: usize) -> Vec<u8> {
    const BEAM: usize = 48;
    let timing = config.timing();
    let mut beam: Vec<Vec<u8>> = vec![Vec::new()];
    for j in 0..len {
        // Candidates as (score, prefix rank, byte), made in (prefix rank, byte) order: the
        // prefixes in the order of their bytes, then each byte (all prefixes have one length).
        let mut next: Vec<(u32, usize, u8)> = Vec::with_capacity(beam.len() * 256);
        let mut order: Vec<usize> = (0..beam.len()).collect();
        order.sort_by(|&a, &b| beam[a].cmp(&beam[b]));
        for (rank, prefix) in order.iter().map(|&i| &beam[i]).enumerate() {
            if timing.fd {
                for v in 0..=255u8 {
                    let mut cand = prefix.clone();
                    cand.push(v);
                    next.push((timing.frame_bits(id, &cand).stuff, rank, v));
                }
            } else {
                // The stuffing of the bits so far (SOF .. this byte, the DLC of a candidate
                // of j + 1 bytes), without the CRC, which depends on bytes not chosen yet:
                // the prefix's state once, then each byte's step from it.
                let mut state = Stuffing::default();
                let header =
                    super::frame::classic_stuffable_bits(id.id, id.extended, &vec![0; j + 1]);
                let header_len = header.len() - 15 - 8 * (j + 1).min(8);
                header[..header_len].iter().for_each(|b| state.push(*b));
                prefix.iter().for_each(|byte| state.push_byte(*byte));
                let after = &Stuffing::byte_steps()[state.index()];
                for v in 0..=255u8 {
                    next.push((state.count + after[usize::from(v)].count, rank, v));
                }
            }
        }
        keep_best(&mut next, BEAM);
        beam = next
            .into_iter()
            .map(|(_, r, v)| {
                let mut p = beam[order[r]].clone();
                p.push(v);
                p
            })
            .collect();
    }
    // The DLC differs for prefixes, so rank the complete candidates again.
    beam.into_iter()
        .max_by_key(|p| (timing.frame_bits(id, p).stuff, std::cmp::Reverse(p.clone())))
        .unwrap_or_default()
}

/// Keeps the `beam` candidates with the highest scores, ties in the order they are in, sorted
/// so: what a stable sort by score (highest first) and a truncation keep, in linear time. The
/// scores are stuff-bit counts, small integers, so a histogram finds the lowest score kept.
fn keep_best(candidates: &mut Vec<(u32, usize, u8)>, beam: usize) {
    let top = candidates.iter().map(|c| c.0 as usize).max().unwrap_or(0);
    let mut per_score = vec![0usize; top + 1];
    candidates.iter().for_each(|c| per_score[c.0 as usize] += 1);
    // `lowest`: the lowest score kept; `above`: how many score higher (always < beam).
    let (mut lowest, mut above) = (top, 0);
    while lowest > 0 && above + per_score[lowest] < beam {
        above += per_score[lowest];
        lowest -= 1;
    }
    let mut room_at_lowest = beam - above;
    candidates.retain(|c| {
        let keep = c.0 as usize > lowest || (c.0 as usize == lowest && room_at_lowest > 0);
        if c.0 as usize == lowest && keep {
            room_at_lowest -= 1;
        }
        keep
    });
    candidates.sort_by_key(|c| std::cmp::Reverse(c.0));
}

/// The bit-stuffing state machine of [`super::frame::stuff_count`], fed one bit at a time.
#[derive(Clone, Copy, Default)]
struct Stuffing {
    count: u32,
    run: u32,
    last: Option<bool>,
}

impl Stuffing {
    fn push(&mut self, b: bool) {
        if Some(b) == self.last {
            self.run += 1;
        } else {
            self.run = 1;
            self.last = Some(b);
        }
        if self.run == 5 {
            self.count += 1;
            self.last = Some(!b);
            self.run = 1;
        }
    }

    fn push_byte(&mut self, byte: u8) {
        for i in (0..8).rev() {
            self.push((byte >> i) & 1 == 1);
        }
    }

    /// The state without its count: which of the `STATES` (run, last bit) pairs it is in.
    fn index(&self) -> usize {
        let last = match self.last {
            None => 0,
            Some(false) => 1,
            Some(true) => 2,
        };
        self.run as usize * 3 + last
    }

    /// Runs 0 to 4 (5 is stuffed at once) times the three last-bit cases.
    const STATES: usize = 15;

    /// Every byte from every state: `byte_steps()[state.index()][byte]` is the state after
    /// the byte from a count of 0, so the beam search adds one count per candidate instead
    /// of feeding it eight bits (the search's candidates share 15 start states).
    fn byte_steps() -> &'static [[Stuffing; 256]; Self::STATES] {
        static STEPS: std::sync::OnceLock<[[Stuffing; 256]; Stuffing::STATES]> =
            std::sync::OnceLock::new();
        STEPS.get_or_init(|| {
            let mut steps = [[Stuffing::default(); 256]; Self::STATES];
            for run in 0..5 {
                for last in [None, Some(false), Some(true)] {
                    let start = Stuffing { count: 0, run, last };
                    for (byte, after) in steps[start.index()].iter_mut().enumerate() {
                        *after = start;
                        after.push_byte(byte as u8);
                    }
                }
            }
            steps
        })
    }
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
    let timing = config.timing();
    let frame =
        timing.seconds(timing.frame_bits(CanId::new(0x2AA, config.extended_ids), &[0x55; 8]));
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
    id: CanId,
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
    /// For sensor nodes: the observation components its frames carry, and the frames
    /// (indices into the bus's sensor frames); for other nodes: their periodic messages.
    signals: Vec<usize>,
    frames: Vec<usize>,
    background: Vec<Background>,
    next_seq: u64,
    last_rx_seq: Option<u64>,
}

#[derive(Clone, Debug)]
struct Background {
    id: CanId,
    name: String,
    period: f64,
    jitter: f64,
    next_nominal: f64,
    next_release: f64,
    bytes: usize,
    payload: Payload,
    worst: Vec<u8>,
}

/// Queues `frame` in a node's transmit `queue`, unless it holds [`TX_QUEUE_FRAMES`] already
/// (a full driver ring refuses it): whether it was queued.
fn enqueue(queue: &mut VecDeque<TxFrame>, frame: TxFrame) -> bool {
    let room = queue.len() < TX_QUEUE_FRAMES;
    if room {
        queue.push_back(frame);
    }
    room
}

impl Node {
    fn new(
        name: String,
        capacity: usize,
        fifo: bool,
        signals: Vec<usize>,
        background: Vec<Background>,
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
            frames: Vec::new(),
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
    pub id: CanId,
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
    pub id: CanId,
    /// Message name.
    pub name: String,
    /// Sending node.
    pub node: String,
    /// Payload bytes.
    pub bytes: usize,
    /// A sensor node's frame (released every control period it sends).
    pub sensor: bool,
}

/// Frames a node's software transmit queue holds besides its mailboxes (as a CAN driver's
/// transmit ring, e.g. SocketCAN's default `txqueuelen` of 10 to 1000): a frame released
/// into a full queue is refused ([`BusCounters::tx_queue_full`]). At a schedulable load a
/// queue holds a few frames; only a saturated bus fills one.
pub const TX_QUEUE_FRAMES: usize = 256;

/// Bus-wide counters.
#[derive(Clone, Debug, Default, Serialize)]
pub struct BusCounters {
    /// Frames refused because their node's transmit queue was full (a saturated bus).
    pub tx_queue_full: u64,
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

/// A frame as a bus logger (candump) records it: every successful transmission.
#[derive(Clone, Debug, PartialEq)]
pub struct LoggedFrame {
    /// End of the transmission on the bus clock, seconds.
    pub time: f64,
    /// Identifier.
    pub id: CanId,
    /// CAN FD frame (with bit-rate switch if `brs`).
    pub fd: bool,
    /// Bit-rate switch.
    pub brs: bool,
    /// Payload.
    pub data: Vec<u8>,
}

/// A sensor frame of the bus: which node sends it and how it encodes its signals.
#[derive(Clone, Debug)]
struct SensorFrame {
    spec: SensorFrameSpec,
    node: usize,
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
    stats: BTreeMap<CanId, MessageStats>,
    counters: BusCounters,
    sensor_frames: Vec<SensorFrame>,
    /// Every successful transmission, when logging (`--log-candump`).
    log: Option<Vec<LoggedFrame>>,
}

impl CanBus {
    /// A bus carrying observations of `obs_len` signals, seeded by `seed`.
    pub fn new(config: BusConfig, obs_len: usize, seed: u64) -> Result<CanBus, SimError> {
        let layouts = config.sensor_layout(obs_len)?;
        let mut rng = SimRng::new(seed, 0xB05);
        let mut nodes = Vec::new();
        let mut sensor_frames = Vec::new();
        for (n, layout) in config.nodes.iter().zip(layouts) {
            let ni = nodes.len();
            let mut node =
                Node::new(n.name.clone(), n.mailboxes, n.fifo, layout.signals, Vec::new());
            for spec in layout.frames {
                node.frames.push(sensor_frames.len());
                sensor_frames.push(SensorFrame { spec, node: ni });
            }
            nodes.push(node);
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
                    Vec::new(),
                    vec![Background {
                        id: CanId::new(id, config.extended_ids),
                        name: format!("bg{k}"),
                        period,
                        jitter: config.background_jitter * period,
                        next_nominal: offset,
                        next_release: offset,
                        bytes: 8,
                        payload: Payload::Random,
                        worst: Vec::new(),
                    }],
                ));
            }
        }
        for msg in &config.messages {
            let bytes = if config.fd { fd_length(msg.bytes).unwrap_or(64) } else { msg.bytes };
            let id = msg.can_id(config.extended_ids);
            let bg = Background {
                id,
                name: msg.name.clone(),
                period: msg.period_us * 1e-6,
                jitter: msg.jitter_us * 1e-6,
                next_nominal: msg.offset_us * 1e-6,
                next_release: msg.offset_us * 1e-6,
                bytes,
                payload: msg.payload,
                worst: worst_payload(&config, id, bytes),
            };
            // Messages of one sender share its node: one mailbox per message.
            let existing = msg.sender.as_ref().and_then(|s| {
                nodes[sensor_nodes..].iter().position(|n| &n.name == s).map(|i| i + sensor_nodes)
            });
            match existing {
                Some(i) => {
                    nodes[i].background.push(bg);
                    nodes[i].capacity += 1;
                }
                None => nodes.push(Node::new(
                    msg.sender.clone().unwrap_or_else(|| msg.name.clone()),
                    1,
                    true,
                    Vec::new(),
                    vec![bg],
                )),
            }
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
            sensor_frames,
            log: None,
        })
    }

    /// Starts recording every successful transmission ([`CanBus::take_log`]).
    pub fn enable_log(&mut self) {
        self.log.get_or_insert_with(Vec::new);
    }

    /// The transmissions recorded since the last call (empty unless logging).
    pub fn take_log(&mut self) -> Vec<LoggedFrame> {
        self.log.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// The sensor frames (observation messages) in the order the bus numbers them.
    pub fn sensor_frame_specs(&self) -> Vec<&SensorFrameSpec> {
        self.sensor_frames.iter().map(|f| &f.spec).collect()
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
        self.sensor_frames.len()
    }

    /// Queues observation `tick`, sampled at `time` (seconds; each node adds its phase).
    pub fn emit(&mut self, tick: u64, time: f64, obs: &[f32]) {
        let period = |ni: usize| self.config.nodes.get(ni).map_or(1, |n| n.period_ticks.max(1));
        let scheduled: Vec<bool> =
            (0..self.sensor_nodes).map(|ni| tick.is_multiple_of(period(ni))).collect();
        let frames: usize = self.sensor_frames.iter().filter(|f| scheduled[f.node]).count();
        let mut sent = vec![false; self.obs_len];
        for (n, s) in self.nodes[..self.sensor_nodes].iter().zip(&scheduled) {
            if *s {
                for &o in &n.signals {
                    if let Some(v) = sent.get_mut(o) {
                        *v = true;
                    }
                }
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
        for (index, f) in self.sensor_frames.iter().enumerate() {
            if !scheduled[f.node] {
                continue;
            }
            let bytes = f.spec.encode(tick, obs);
            let node = &mut self.nodes[f.node];
            let seq = node.next_seq;
            node.next_seq += 1;
            // A frame refused by a full queue is lost at its sender (its observation never
            // completes).
            let frame = TxFrame {
                id: f.spec.id,
                bytes,
                release: time + phases[f.node],
                source: Source::Sensor { tick, index },
                seq,
            };
            self.counters.tx_queue_full += u64::from(!enqueue(&mut node.queue, frame));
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
            for bg in &mut node.background {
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
                    let frame = TxFrame {
                        id: bg.id,
                        bytes,
                        release: bg.next_release,
                        source: Source::Background,
                        seq,
                    };
                    self.counters.tx_queue_full += u64::from(!enqueue(&mut node.queue, frame));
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
            for bg in &n.background {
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
        let timing = self.config.timing();
        let bits = timing.frame_bits(frame.id, &frame.bytes);
        let total_bits = bits.nominal + bits.data;
        let duration = timing.seconds(bits);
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
        if let Some(log) = &mut self.log {
            log.push(LoggedFrame {
                time: self.now,
                id: frame.id,
                fd: self.config.fd,
                brs: self.config.fd && self.config.data_bitrate > self.config.bitrate,
                data: frame.bytes.clone(),
            });
        }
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
            let now = self.now;
            // Frame `index` carries its slots' observation components.
            let spec = &self.sensor_frames[index].spec;
            for slot in &spec.slots {
                let v = slot.codec.decode(&frame.bytes) as f32;
                if let Some(h) = self.held.get_mut(slot.obs)
                    && h.0 <= tick
                {
                    *h = (tick, v);
                }
                if let Some(a) = self.assembly.get_mut(&tick)
                    && let Some(x) = a.obs.get_mut(slot.obs)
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

    /// Every message the configuration can put on the bus, by priority, whether or not one
    /// has got through (a starved message has none).
    pub fn configured_messages(&self) -> Vec<ConfiguredMessage> {
        let mut out: Vec<ConfiguredMessage> = self
            .sensor_frames
            .iter()
            .map(|f| ConfiguredMessage {
                id: f.spec.id,
                name: f.spec.name.clone(),
                node: self.nodes[f.node].name.clone(),
                bytes: f.spec.bytes,
                sensor: true,
            })
            .collect();
        for node in &self.nodes[self.sensor_nodes..] {
            for bg in &node.background {
                out.push(ConfiguredMessage {
                    id: bg.id,
                    name: bg.name.clone(),
                    node: node.name.clone(),
                    bytes: bg.bytes,
                    sensor: false,
                });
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

#[cfg(test)]
mod tests {
    use super::*;

    /// The beam search as first written (every candidate's frame built and stuffed from
    /// scratch): the incremental one must pick the same payloads.
    fn worst_payload_reference(config: &BusConfig, id: CanId, len: usize) -> Vec<u8> {
        let mut beam: Vec<Vec<u8>> = vec![Vec::new()];
        for _ in 0..len {
            let mut next: Vec<(u32, Vec<u8>)> = Vec::new();
            for prefix in &beam {
                for v in 0..=255u8 {
                    let mut cand = prefix.clone();
                    cand.push(v);
                    let bits =
                        super::super::frame::classic_stuffable_bits(id.id, id.extended, &cand);
                    next.push((super::super::frame::stuff_count(&bits[..bits.len() - 15]), cand));
                }
            }
            next.sort_by(|a, b| b.0.cmp(&a.0).then_with(|| a.1.cmp(&b.1)));
            next.truncate(48);
            beam = next.into_iter().map(|(_, p)| p).collect();
        }
        beam.into_iter()
            .max_by_key(|p| (config.timing().frame_bits(id, p).stuff, std::cmp::Reverse(p.clone())))
            .unwrap_or_default()
    }

    /// A message at the highest priority sent as often as its frame allows keeps the bus
    /// busy: the sensor node behind it never sends, and its queue stops at TX_QUEUE_FRAMES
    /// (the frames beyond are refused and counted) instead of growing with the run.
    #[test]
    fn a_saturated_bus_keeps_every_transmit_queue_bounded() {
        let mut cfg: BusConfig = toml::from_str(
            "bitrate = 125000\n[[nodes]]\nname = \"s\"\nid = 0x100\n[[messages]]\nname = \"hog\"\nid = 0x001\nperiod_us = 10000\npayload = \"zeros\"\n",
        )
        .unwrap();
        let t = cfg.timing();
        // The hog's longest frame (zeros stuff the most), so it is always queued.
        let frame = t.seconds(t.frame_bits(CanId::new(1, false), &[0; 8]));
        cfg.messages[0].period_us = frame * 1e6 * 0.999;
        cfg.validate().unwrap();
        let mut bus = CanBus::new(cfg, 3, 0).unwrap();
        let period = 0.01;
        for tick in 0..400u64 {
            bus.emit(tick, tick as f64 * period, &[0.0; 3]);
            bus.advance_to((tick + 1) as f64 * period);
            for n in &bus.nodes {
                assert!(n.queue.len() <= TX_QUEUE_FRAMES, "{}: {}", n.name, n.queue.len());
            }
        }
        let k = bus.counters();
        assert!(k.tx_queue_full > 0, "the queues never filled: {k:?}");
        assert!(k.frames_ok > 0);
    }

    #[test]
    fn keep_best_keeps_what_a_stable_sort_and_truncate_keep() {
        let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
        for (n, spread) in [(0, 4), (5, 4), (48, 1), (49, 3), (300, 1), (12_288, 6), (12_288, 40)] {
            let candidates: Vec<(u32, usize, u8)> = (0..n)
                .map(|k| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    ((x % spread) as u32, k / 256, (k % 256) as u8)
                })
                .collect();
            let mut sorted = candidates.clone();
            sorted.sort_by_key(|c| std::cmp::Reverse(c.0));
            sorted.truncate(48);
            let mut kept = candidates;
            keep_best(&mut kept, 48);
            assert_eq!(kept, sorted, "{n} candidates, scores 0..{spread}");
        }
    }

    #[test]
    fn byte_steps_equal_feeding_the_bits() {
        for run in 0..5 {
            for last in [None, Some(false), Some(true)] {
                for count in [0, 7] {
                    let start = Stuffing { count, run, last };
                    for byte in 0..=255u8 {
                        let mut fed = start;
                        fed.push_byte(byte);
                        let step = Stuffing::byte_steps()[start.index()][usize::from(byte)];
                        assert_eq!(
                            (start.count + step.count, step.run, step.last),
                            (fed.count, fed.run, fed.last),
                            "run {run}, last {last:?}, byte {byte:#04x}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn incremental_worst_payload_equals_the_reference() {
        let config = BusConfig::default();
        for (id, extended) in
            [(0x000, false), (0x101, false), (0x7FF, false), (0x18FF1001, true), (0x0, true)]
        {
            for len in [0, 1, 3, 8] {
                let id = CanId::new(id, extended);
                assert_eq!(
                    worst_payload(&config, id, len),
                    worst_payload_reference(&config, id, len),
                    "{id:?} {len}"
                );
            }
        }
    }
}
