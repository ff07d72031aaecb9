//! can-utils' log format (`candump -l`, read by `canplayer` and `log2asc`), written by
//! `run --log-candump` and read by `replay --candump`.
//!
//! One frame per line: `(SECONDS.MICROS) IFACE ID#DATA` for classic frames and
//! `(SECONDS.MICROS) IFACE ID##FDATA` for CAN FD, where `ID` is 3 hex digits for 11-bit and 8
//! for 29-bit identifiers, `DATA` the payload in hex and `F` the FD flags nibble (1: bit-rate
//! switch, 2: error-state indicator). Remote frames (`ID#R`) and error frames are read and
//! skipped. The simulator writes the bus clock (seconds from the start of the run) rounded
//! down to the microsecond; a frame is in the log when it was transmitted successfully, as a
//! bus logger sees it (also when the controller then dropped it).
//!
//! Decoding back into observations ([`ticks_from_log`]): the sensor messages' signals are
//! decoded with the DBC; each frame is assigned the emission tick of its sample either from
//! the rolling counter signal (exact while a frame is less than 2^bits ticks late) or from its
//! timestamp (the control period it was seen in: exact only without delays); an observation
//! is complete when every sensor message scheduled for its tick has arrived, and reaches the
//! controller at its first read (`control_offset` into a period) at or after its last frame.

use crate::can::bus::LoggedFrame;
use crate::can::frame::CanId;
use crate::can::signal::SensorFrameSpec;
use crate::error::SimError;
use std::collections::BTreeMap;
use std::path::Path;

/// One line of the log.
pub fn format_line(f: &LoggedFrame, iface: &str) -> String {
    let micros = (f.time.max(0.0) * 1e6).floor() as u64;
    let data: String = f.data.iter().map(|b| format!("{b:02X}")).collect();
    if f.fd {
        let flags = if f.brs { 1 } else { 0 };
        format!(
            "({}.{:06}) {iface} {}##{flags:X}{data}",
            micros / 1_000_000,
            micros % 1_000_000,
            f.id.hex()
        )
    } else {
        format!("({}.{:06}) {iface} {}#{data}", micros / 1_000_000, micros % 1_000_000, f.id.hex())
    }
}

/// The whole log as text.
pub fn format_log(frames: &[LoggedFrame], iface: &str) -> String {
    let mut s = String::with_capacity(frames.len() * 40);
    for f in frames {
        s.push_str(&format_line(f, iface));
        s.push('\n');
    }
    s
}

/// A parsed data frame.
#[derive(Clone, Debug, PartialEq)]
pub struct DumpFrame {
    /// Timestamp, seconds.
    pub time: f64,
    /// Interface name.
    pub iface: String,
    /// Identifier.
    pub id: CanId,
    /// CAN FD.
    pub fd: bool,
    /// Payload.
    pub data: Vec<u8>,
}

/// Pairs of hex digits as bytes (`None` unless every character is a hex digit and there is
/// an even number of them; no signs, no spaces).
fn hex_bytes(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok()).collect()
}

/// Largest timestamp a log may carry, seconds (10 integer digits, as `candump -l` writes
/// them: epoch time until the year 2286).
pub const MAX_TIMESTAMP: f64 = 9_999_999_999.999_999;

/// `(SECONDS.FRACTION)`: decimal digits only, at most 10 before the point and 9 after.
fn parse_timestamp(ts: &str) -> Option<f64> {
    let inner = ts.strip_prefix('(')?.strip_suffix(')')?;
    let (int, frac) = inner.split_once('.').unwrap_or((inner, ""));
    let digits = |s: &str| s.bytes().all(|b| b.is_ascii_digit());
    if int.is_empty() || int.len() > 10 || frac.len() > 9 || !digits(int) || !digits(frac) {
        return None;
    }
    if inner.ends_with('.') {
        return None;
    }
    inner.parse().ok()
}

/// The payload lengths a CAN FD frame can have.
const FD_LENGTHS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// Parses one line: exactly `(TIMESTAMP) IFACE FRAME` (a fourth field only as candump's
/// direction flag, `R` or `T`), where FRAME is `ID#DATA`, `ID#R` (remote, optionally with its
/// length digit), `ID##FDATA` (CAN FD) or an error frame. `Ok(None)` for blank lines, remote
/// and error frames. Errors name the field and never echo more than it.
pub fn parse_line(line: &str) -> Result<Option<DumpFrame>, String> {
    let line = line.trim_matches(|c| c == ' ' || c == '\t');
    if line.is_empty() {
        return Ok(None);
    }
    if line.chars().any(|c| c.is_control() && c != '\t') {
        return Err("a control character in the line (CR-only line endings? convert them with `tr '\\r' '\\n'`)".into());
    }
    let fields: Vec<&str> = line.split_whitespace().collect();
    let (ts, iface, frame) = match fields.as_slice() {
        [ts, iface, frame] | [ts, iface, frame, "R" | "T"] => (*ts, *iface, *frame),
        [_, _, _, extra, ..] => {
            return Err(format!(
                "unexpected `{}` after the frame: a line is `(TIMESTAMP) IFACE ID#DATA`",
                shorten(extra)
            ));
        }
        _ => return Err("expected `(TIMESTAMP) IFACE ID#DATA`".into()),
    };
    let time = parse_timestamp(ts)
        .ok_or_else(|| format!("`{}` is not a timestamp like (1700000000.123456)", shorten(ts)))?;
    let (id_text, rest) = frame
        .split_once('#')
        .ok_or_else(|| format!("`{}` has no `#` between ID and data", shorten(frame)))?;
    if id_text.is_empty() || !id_text.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(format!("`{}` is not a hex CAN ID", shorten(id_text)));
    }
    let value = u32::from_str_radix(id_text, 16)
        .map_err(|_| format!("`{}` is not a hex CAN ID", shorten(id_text)))?;
    if value & 0x2000_0000 != 0 && id_text.len() == 8 {
        return Ok(None); // error frame (CAN_ERR_FLAG)
    }
    let id = match id_text.len() {
        3 if value <= 0x7FF => CanId::new(value, false),
        8 if value <= 0x1FFF_FFFF => CanId::new(value, true),
        _ => {
            return Err(format!(
                "`{}`: an ID has 3 hex digits (11-bit, at most 7FF) or 8 (29-bit)",
                shorten(id_text)
            ));
        }
    };
    if let Some(dlc) = rest.strip_prefix('R') {
        // Remote frame, optionally with its length code.
        if dlc.len() > 1 || !dlc.bytes().all(|b| b.is_ascii_digit() && b <= b'8') {
            return Err(format!("`{}` is not a remote frame like `R` or `R8`", shorten(rest)));
        }
        return Ok(None);
    }
    let (fd, data_text) = match rest.strip_prefix('#') {
        Some(fd) => {
            let flags = fd.get(..1).filter(|f| f.bytes().all(|b| b.is_ascii_hexdigit()));
            flags.ok_or("`##` needs a flags digit (0-F) before the data")?;
            (true, &fd[1..])
        }
        None => (false, rest),
    };
    // A classic 8-byte frame may carry its raw length code 9-F as `_C`.
    let data_text = match data_text.split_once('_') {
        Some((d, dlc)) if !fd && d.len() == 16 && dlc.len() == 1 => {
            if !matches!(dlc.as_bytes()[0], b'9' | b'A'..=b'F' | b'a'..=b'f') {
                return Err(format!("`_{}` is not a length code 9-F", shorten(dlc)));
            }
            d
        }
        Some(_) => return Err("`_` is only a length code 9-F after 8 data bytes".into()),
        None => data_text,
    };
    let data =
        hex_bytes(data_text).ok_or_else(|| format!("`{}` is not hex data", shorten(data_text)))?;
    if !fd && data.len() > 8 {
        return Err(format!("{} data bytes, more than a classic frame holds", data.len()));
    }
    if fd && !FD_LENGTHS.contains(&data.len()) {
        return Err(format!(
            "{} data bytes is not a CAN FD length (0-8, 12, 16, 20, 24, 32, 48, 64)",
            data.len()
        ));
    }
    Ok(Some(DumpFrame { time, iface: iface.to_string(), id, fd, data }))
}

/// At most 24 characters of a field, for error messages (a garbage field is not echoed
/// whole).
fn shorten(s: &str) -> String {
    let mut out: String = s.chars().take(24).collect();
    if s.chars().count() > 24 {
        out.push_str("...");
    }
    out
}

/// The frames of a log, read line by line (constant memory): `(line number, frame)`, or the
/// first error with its line number. Lines end in LF or CRLF; invalid UTF-8 is refused
/// without echoing the bytes.
pub fn frames_of<R: std::io::BufRead>(
    reader: R,
    path: &Path,
) -> impl Iterator<Item = Result<(usize, DumpFrame), SimError>> {
    let path = path.to_path_buf();
    let mut failed = false;
    reader.split(b'\n').enumerate().filter_map(move |(i, line)| {
        if failed {
            return None;
        }
        let at = |e: String| SimError::BadLog(format!("{} line {}: {e}", path.display(), i + 1));
        let r = (|| {
            let mut bytes = line.map_err(|e| SimError::Io(path.clone(), e))?;
            if bytes.last() == Some(&b'\r') {
                bytes.pop();
            }
            let text = String::from_utf8(bytes).map_err(|_| at("not UTF-8 text".into()))?;
            parse_line(&text).map_err(at)
        })();
        match r {
            Ok(Some(f)) => Some(Ok((i + 1, f))),
            Ok(None) => None,
            Err(e) => {
                failed = true;
                Some(Err(e))
            }
        }
    })
}

/// Reads a whole log file (tests and small logs; `replay` streams with [`frames_of`]).
pub fn read_log(path: &Path) -> Result<Vec<DumpFrame>, SimError> {
    let file = crate::inputs::open(path)?;
    frames_of(std::io::BufReader::new(file), path).map(|r| r.map(|(_, f)| f)).collect()
}

/// How a replayed frame's emission tick is found.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Emission {
    /// The rolling counter signal the mapping names (`counter`).
    Counter,
    /// The control period the frame's timestamp falls in.
    Timestamp,
}

/// One control tick of a replay: the observations that reached the controller in it, with
/// their emission ticks.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayTick {
    /// Control tick.
    pub tick: u64,
    /// (emission tick, observation).
    pub frames: Vec<(u64, Vec<f32>)>,
}

/// What a replay made of a log.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LogSummary {
    /// Frames read.
    pub frames: usize,
    /// Frames of the sensor messages.
    pub sensor_frames: usize,
    /// Complete observations.
    pub observations: usize,
    /// Observations of which some frame never came (within the log, or within
    /// [`PENDING_TICKS`] of its tick).
    pub incomplete: usize,
    /// Time of tick 0, seconds.
    pub t0: f64,
    /// Sensor-message frames not decoded because they are malformed for the network: shorter
    /// than the DBC's message, or CAN FD on a classic network.
    pub malformed: usize,
    /// Frames on interfaces other than the one decoded (with `--interface`).
    pub other_interface: usize,
}

/// How many control ticks a candump replay covers by default, from t0 to its last frame (at
/// 50 ms, 83 minutes; the output is a few KB a tick, so about 300 MB): the work and the
/// output a log sets are bounded, and a timestamp further out (a typo, a clock jump) is
/// refused before anything is written for it. `replay --max-ticks` raises it.
pub const DEFAULT_MAX_REPLAY_TICKS: u64 = 100_000;

/// The largest `--max-ticks` (at 50 ms, 58 days).
pub const MAX_REPLAY_TICKS: u64 = 100_000_000;

/// An observation still missing frames this many ticks after its tick is given up (counted
/// incomplete), so that lost frames do not accumulate over a long log.
pub const PENDING_TICKS: u64 = 4096;

/// How a replay decodes a log: the sensor messages with their nodes' sampling periods
/// (ticks), the observation size, the control period (s), the controller's read point
/// (fraction of a period), the time of tick 0 (`None`: the start of the control period of
/// the log's first frame) and how emission ticks are found.
#[derive(Clone, Debug)]
pub struct DecodeConfig {
    /// Sensor messages and their nodes' sampling periods (ticks).
    pub sensors: Vec<(SensorFrameSpec, u64)>,
    /// Observation size.
    pub obs_len: usize,
    /// Control period, seconds.
    pub period: f64,
    /// The controller's read point, a fraction of a period.
    pub offset: f64,
    /// Time of tick 0; `None` takes it from the log.
    pub t0: Option<f64>,
    /// How a frame's emission tick is found.
    pub emission: Emission,
    /// The interface whose frames are decoded (`None`: the log must hold one).
    pub interface: Option<String>,
    /// Whether the network is CAN FD (a classic network's frames are never FD).
    pub fd: bool,
    /// Most ticks from tick 0 to the log's last frame ([`DEFAULT_MAX_REPLAY_TICKS`]).
    pub max_ticks: u64,
}

impl DecodeConfig {
    /// How `replay --candump` decodes a log of a DBC network, given the bus configuration
    /// the network makes for observations of `obs_len` values every `period` seconds: its
    /// sensor messages and the controller's read point. `emission` defaults to the counter
    /// signal where the mapping names one (`has_counter`), else timestamps.
    pub fn for_bus(
        bus: &crate::can::BusConfig,
        has_counter: bool,
        obs_len: usize,
        period: f64,
        t0: Option<f64>,
        emission: Option<Emission>,
    ) -> DecodeConfig {
        let sensors = bus
            .nodes
            .iter()
            .flat_map(|n| n.frames.iter().map(move |f| (f.clone(), n.period_ticks)))
            .collect();
        let emission =
            emission.unwrap_or(if has_counter { Emission::Counter } else { Emission::Timestamp });
        DecodeConfig {
            sensors,
            obs_len,
            period,
            offset: bus.control_offset,
            t0,
            emission,
            interface: None,
            fd: bus.fd,
            max_ticks: DEFAULT_MAX_REPLAY_TICKS,
        }
    }
}

struct Pending {
    obs: Vec<f32>,
    got: Vec<bool>,
    last: f64,
}

/// Decodes a stream of frames into per-tick deliveries, one tick at a time: a tick is
/// yielded as soon as no later frame can add to it (frames come in time order, which is
/// checked), so a log of any length decodes in memory bounded by [`PENDING_TICKS`] and the
/// frames of one read tick.
pub struct Decoder<I> {
    frames: I,
    cfg: DecodeConfig,
    t0: Option<f64>,
    pending: BTreeMap<u64, Pending>,
    held: Vec<f32>,
    arrivals: BTreeMap<u64, Vec<(u64, Vec<f32>)>>,
    next_tick: u64,
    last_tick: u64,
    previous: Option<(f64, usize)>,
    ready: std::collections::VecDeque<ReplayTick>,
    done: bool,
    summary: std::rc::Rc<std::cell::Cell<LogSummary>>,
    name: String,
    /// The interface of the log's first frame (when no `--interface` is named).
    interface: Option<String>,
}

impl<I: Iterator<Item = Result<(usize, DumpFrame), SimError>>> Decoder<I> {
    /// A decoder of `frames` (from [`frames_of`]; `name` names the log in errors).
    pub fn new(frames: I, cfg: DecodeConfig, name: &str) -> Result<Self, SimError> {
        if cfg.emission == Emission::Counter
            && let Some((s, _)) = cfg.sensors.iter().find(|(s, _)| s.counter.is_none())
        {
            return Err(SimError::BadOption(format!(
                "--emission counter: sensor message {} has no counter signal (name one with `counter` in the mapping, or use --emission timestamp)",
                s.name
            )));
        }
        if let Some(t0) = cfg.t0
            && !(t0.is_finite() && (0.0..=MAX_TIMESTAMP).contains(&t0))
        {
            return Err(SimError::BadOption(format!(
                "--t0 {t0:e}: the time of tick 0 is a log timestamp, 0 to {MAX_TIMESTAMP} s"
            )));
        }
        Ok(Decoder {
            frames,
            t0: cfg.t0,
            held: vec![0.0; cfg.obs_len],
            cfg,
            pending: BTreeMap::new(),
            arrivals: BTreeMap::new(),
            next_tick: 0,
            last_tick: 0,
            previous: None,
            ready: Default::default(),
            done: false,
            summary: Default::default(),
            name: name.to_string(),
            interface: None,
        })
    }

    /// What the decoder has made of the log so far (complete once it has yielded its last
    /// tick); shared, so that it can be read after the ticks were handed on.
    pub fn summary(&self) -> std::rc::Rc<std::cell::Cell<LogSummary>> {
        self.summary.clone()
    }

    fn bad(&self, line: usize, e: String) -> SimError {
        SimError::BadLog(format!("{} line {line}: {e}", self.name))
    }

    fn take(&mut self, line: usize, f: DumpFrame) -> Result<(), SimError> {
        let mut summary = self.summary.get();
        summary.frames += 1;
        // One bus: the named interface, or else the one the log holds (a log of two is
        // refused, not decoded as one bus).
        match (&self.cfg.interface, &self.interface) {
            (Some(want), _) if *want != f.iface => {
                summary.other_interface += 1;
                self.summary.set(summary);
                return Ok(());
            }
            (None, Some(first)) if *first != f.iface => {
                return Err(self.bad(
                    line,
                    format!(
                        "a frame on {}, where the log began on {first}: a replay decodes one bus; name it with --interface {first} (or {})",
                        f.iface, f.iface
                    ),
                ));
            }
            (None, None) => self.interface = Some(f.iface.clone()),
            _ => {}
        }
        if let Some((prev, prev_line)) = self.previous
            && f.time < prev
        {
            return Err(self.bad(
                line,
                format!(
                    "timestamp {:.6} is earlier than line {prev_line}'s {prev:.6}: a replay reads one log in time order (two logs concatenated?)",
                    f.time
                ),
            ));
        }
        self.previous = Some((f.time, line));
        let period = self.cfg.period;
        // Tick 0 by default: the start of the control period of the first frame, so that a
        // simulator log (bus clock from 0) and a `candump -l` log (epoch time) both start at
        // their first period.
        let t0 = *self.t0.get_or_insert_with(|| (f.time / period).floor() * period);
        summary.t0 = t0;
        if f.time < t0 {
            return Err(self.bad(
                line,
                format!(
                    "timestamp {:.6} is before --t0 {t0}: tick 0 must not follow a frame",
                    f.time
                ),
            ));
        }
        let span = (f.time - t0) / period;
        if span > self.cfg.max_ticks as f64 {
            return Err(self.bad(
                line,
                format!(
                    "timestamp {:.6} is {span:.0} control periods after tick 0 ({t0}); the replay covers at most --max-ticks {} (raise it up to {MAX_REPLAY_TICKS}, set --t0 or cut the log)",
                    f.time, self.cfg.max_ticks
                ),
            ));
        }
        let offset = self.cfg.offset;
        let read_tick =
            |time: f64| -> u64 { ((time - t0) / period - offset).ceil().max(0.0) as u64 };
        let now_tick = read_tick(f.time);
        self.last_tick = self.last_tick.max(now_tick);
        if let Some(k) = self.cfg.sensors.iter().position(|(s, _)| s.id == f.id) {
            summary.sensor_frames += 1;
            let spec = &self.cfg.sensors[k].0;
            // A frame shorter than the DBC's message (its signals would read bytes it does
            // not have) or an FD frame on a classic network is not this message: counted,
            // not decoded.
            if f.data.len() < spec.bytes || (f.fd && !self.cfg.fd) {
                summary.malformed += 1;
                self.summary.set(summary);
                return Ok(());
            }
            let tick = match self.cfg.emission {
                Emission::Timestamp => ((f.time - t0) / period).floor().max(0.0) as u64,
                Emission::Counter => {
                    let c = spec.counter.as_ref().expect("checked in new");
                    let modulus = 1u64 << c.size.min(63);
                    let raw = c.get_raw(&f.data) % modulus;
                    // The latest tick at or before this read with that counter value.
                    let base = now_tick - now_tick % modulus;
                    let t = base + raw;
                    if t > now_tick { t.saturating_sub(modulus) } else { t }
                }
            };
            // Which messages this tick's observation needs: those whose node samples at it.
            let needed: Vec<bool> =
                self.cfg.sensors.iter().map(|(_, p)| tick.is_multiple_of(*p)).collect();
            let (obs_len, count) = (self.cfg.obs_len, self.cfg.sensors.len());
            let p = self.pending.entry(tick).or_insert_with(|| Pending {
                obs: vec![f32::NAN; obs_len],
                got: vec![false; count],
                last: f.time,
            });
            p.got[k] = true;
            p.last = p.last.max(f.time);
            for slot in &spec.slots {
                if let Some(x) = p.obs.get_mut(slot.obs) {
                    *x = slot.codec.decode(&f.data) as f32;
                }
            }
            if needed.iter().zip(&p.got).all(|(n, g)| !n || *g) {
                let mut p = self.pending.remove(&tick).expect("present");
                // Components of nodes that did not sample at this tick: their last values.
                for (x, h) in p.obs.iter_mut().zip(self.held.iter_mut()) {
                    if x.is_nan() {
                        *x = *h;
                    } else {
                        *h = *x;
                    }
                }
                summary.observations += 1;
                self.arrivals.entry(read_tick(p.last)).or_default().push((tick, p.obs));
            }
        }
        // Observations that have waited too long are given up.
        while let Some((&tick, _)) = self.pending.first_key_value() {
            if tick + PENDING_TICKS >= now_tick {
                break;
            }
            self.pending.pop_first();
            summary.incomplete += 1;
        }
        self.summary.set(summary);
        // Later frames are read at `now_tick` or after: every tick before it is final.
        self.release(now_tick);
        Ok(())
    }

    /// Moves the ticks before `end` to the ready queue.
    fn release(&mut self, end: u64) {
        while self.next_tick < end {
            let frames = self.arrivals.remove(&self.next_tick).unwrap_or_default();
            self.ready.push_back(ReplayTick { tick: self.next_tick, frames });
            self.next_tick += 1;
        }
    }
}

impl<I: Iterator<Item = Result<(usize, DumpFrame), SimError>>> Iterator for Decoder<I> {
    type Item = Result<ReplayTick, SimError>;

    fn next(&mut self) -> Option<Self::Item> {
        loop {
            if let Some(t) = self.ready.pop_front() {
                return Some(Ok(t));
            }
            if self.done {
                return None;
            }
            match self.frames.next() {
                Some(Ok((line, f))) => {
                    if let Err(e) = self.take(line, f) {
                        self.done = true;
                        return Some(Err(e));
                    }
                }
                Some(Err(e)) => {
                    self.done = true;
                    return Some(Err(e));
                }
                None => {
                    self.done = true;
                    let mut summary = self.summary.get();
                    if summary.frames == 0 {
                        return Some(Err(SimError::BadLog(format!(
                            "{}: no CAN frames in the log",
                            self.name
                        ))));
                    }
                    if summary.sensor_frames == 0 {
                        let ids: Vec<String> =
                            self.cfg.sensors.iter().map(|(s, _)| s.id.hex()).collect();
                        return Some(Err(SimError::BadLog(format!(
                            "{}: none of the network's sensor messages ({}) is in the log",
                            self.name,
                            ids.join(", ")
                        ))));
                    }
                    summary.incomplete += self.pending.len();
                    self.summary.set(summary);
                    let end = self.arrivals.keys().next_back().copied().unwrap_or(0);
                    self.release(end.max(self.last_tick) + 1);
                }
            }
        }
    }
}

/// Decodes a whole in-memory log ([`Decoder`] over `log`, tick 0 at `t0`).
pub fn ticks_from_log(
    log: &[DumpFrame],
    sensors: &[(SensorFrameSpec, u64)],
    obs_len: usize,
    period: f64,
    offset: f64,
    t0: f64,
    emission: Emission,
) -> Result<(Vec<ReplayTick>, LogSummary), SimError> {
    let cfg = DecodeConfig {
        sensors: sensors.to_vec(),
        obs_len,
        period,
        offset,
        t0: Some(t0),
        emission,
        interface: None,
        fd: true,
        max_ticks: MAX_REPLAY_TICKS,
    };
    let frames = log.iter().cloned().enumerate().map(|(i, f)| Ok((i + 1, f)));
    let decoder = Decoder::new(frames, cfg, "log")?;
    let summary = decoder.summary();
    let ticks = decoder.collect::<Result<Vec<_>, _>>()?;
    Ok((ticks, summary.get()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_round_trip_in_both_formats() {
        for (f, text) in [
            (
                LoggedFrame {
                    time: 1.5,
                    id: CanId::new(0x123, false),
                    fd: false,
                    brs: false,
                    data: vec![0xDE, 0xAD],
                },
                "(1.500000) can0 123#DEAD",
            ),
            (
                LoggedFrame {
                    time: 0.000002,
                    id: CanId::new(0x18FF1001, true),
                    fd: true,
                    brs: true,
                    data: vec![1; 12],
                },
                "(0.000002) can0 18FF1001##1010101010101010101010101",
            ),
        ] {
            let line = format_line(&f, "can0");
            assert_eq!(line, text);
            let back = parse_line(&line).unwrap().unwrap();
            assert_eq!((back.id, back.fd, &back.data), (f.id, f.fd, &f.data));
            assert!((back.time - f.time).abs() < 1e-6);
        }
        assert_eq!(parse_line("(1.0) can0 123#R").unwrap(), None);
        for bad in [
            "(x) can0 123#00",
            "(1.0) can0 1234#00",
            "(1.0) can0 123#0",
            "(1.0) can0",
            "(1.0) can0 123#001122334455667788",
        ] {
            assert!(parse_line(bad).is_err(), "{bad}");
        }
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(4000))]
        /// Any text, and any mutation of a valid line, is parsed or refused: never a panic,
        /// and an accepted frame always has a valid ID and length.
        #[test]
        fn arbitrary_lines_never_panic(line in "\\PC{0,80}", cut in 0usize..40, byte in 0u8..128) {
            if let Ok(Some(f)) = parse_line(&line) {
                let max = if f.fd { 64 } else { 8 };
                proptest::prop_assert!(f.data.len() <= max);
                proptest::prop_assert!(f.time.is_finite() && f.time >= 0.0);
            }
            let mut good = String::from("(1700000000.123456) can0 18FF1001##1DEADBEEF");
            good.truncate(cut.min(good.len()));
            good.push(byte as char);
            let _ = parse_line(&good);
        }
    }
}
