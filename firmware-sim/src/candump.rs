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

fn hex_bytes(s: &str) -> Option<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        return None;
    }
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(s.get(i..i + 2)?, 16).ok()).collect()
}

/// Parses one line: `Ok(None)` for blank lines, remote and error frames.
pub fn parse_line(line: &str) -> Result<Option<DumpFrame>, String> {
    let line = line.trim();
    if line.is_empty() {
        return Ok(None);
    }
    let mut parts = line.split_whitespace();
    let (Some(ts), Some(iface), Some(frame)) = (parts.next(), parts.next(), parts.next()) else {
        return Err("expected `(TIMESTAMP) IFACE ID#DATA`".into());
    };
    let time: f64 = ts
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .and_then(|t| t.parse().ok())
        .filter(|t: &f64| t.is_finite() && *t >= 0.0)
        .ok_or_else(|| format!("`{ts}` is not a timestamp like (1700000000.123456)"))?;
    let (id_text, rest) =
        frame.split_once('#').ok_or_else(|| format!("`{frame}` has no `#` between ID and data"))?;
    let value =
        u32::from_str_radix(id_text, 16).map_err(|_| format!("`{id_text}` is not a hex CAN ID"))?;
    if value & 0x2000_0000 != 0 && id_text.len() == 8 {
        return Ok(None); // error frame (CAN_ERR_FLAG)
    }
    let id = match id_text.len() {
        3 if value <= 0x7FF => CanId::new(value, false),
        8 if value <= 0x1FFF_FFFF => CanId::new(value, true),
        _ => return Err(format!("`{id_text}`: an ID has 3 hex digits (11-bit) or 8 (29-bit)")),
    };
    if rest.starts_with('R') {
        return Ok(None); // remote frame
    }
    let (fd, data_text) = match rest.strip_prefix('#') {
        Some(fd) => {
            let flags = fd.get(..1).ok_or("`##` needs a flags digit")?;
            u8::from_str_radix(flags, 16)
                .map_err(|_| format!("`{flags}` is not an FD flags digit"))?;
            (true, &fd[1..])
        }
        None => (false, rest),
    };
    // Newer candump logs may append the direction and length code after a space; the data
    // ends at the first character that is not hex.
    let data = hex_bytes(data_text).ok_or_else(|| format!("`{data_text}` is not hex data"))?;
    let max = if fd { 64 } else { 8 };
    if data.len() > max {
        return Err(format!(
            "{} data bytes, more than a {} frame holds",
            data.len(),
            if fd { "CAN FD" } else { "classic" }
        ));
    }
    Ok(Some(DumpFrame { time, iface: iface.to_string(), id, fd, data }))
}

/// Reads a whole log file.
pub fn read_log(path: &Path) -> Result<Vec<DumpFrame>, SimError> {
    let text = std::fs::read_to_string(path).map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if let Some(f) = parse_line(line)
            .map_err(|e| SimError::BadInput(format!("{} line {}: {e}", path.display(), i + 1)))?
        {
            out.push(f);
        }
    }
    Ok(out)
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
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LogSummary {
    /// Frames read.
    pub frames: usize,
    /// Frames of the sensor messages.
    pub sensor_frames: usize,
    /// Complete observations.
    pub observations: usize,
    /// Observations of which some frame never came (within the log).
    pub incomplete: usize,
}

/// Decodes the sensor frames of `log` into per-tick deliveries. `sensors` are the sensor
/// messages with their sending nodes' sampling periods (ticks), `obs_len` the observation
/// size, `period` the control period and `offset` the controller's read point (fraction of
/// a period), `t0` the time of tick 0.
pub fn ticks_from_log(
    log: &[DumpFrame],
    sensors: &[(SensorFrameSpec, u64)],
    obs_len: usize,
    period: f64,
    offset: f64,
    t0: f64,
    emission: Emission,
) -> Result<(Vec<ReplayTick>, LogSummary), SimError> {
    if emission == Emission::Counter
        && let Some((s, _)) = sensors.iter().find(|(s, _)| s.counter.is_none())
    {
        return Err(SimError::BadInput(format!(
            "--emission counter: sensor message {} has no counter signal (name one with `counter` in the mapping, or use --emission timestamp)",
            s.name
        )));
    }
    struct Pending {
        obs: Vec<f32>,
        got: Vec<bool>,
        last: f64,
    }
    let mut pending: BTreeMap<u64, Pending> = BTreeMap::new();
    let mut held: Vec<f32> = vec![0.0; obs_len];
    let mut arrivals: BTreeMap<u64, Vec<(u64, Vec<f32>)>> = BTreeMap::new();
    let mut summary = LogSummary { frames: log.len(), ..LogSummary::default() };
    let mut last_tick = 0u64;
    let read_tick = |time: f64| -> u64 { ((time - t0) / period - offset).ceil().max(0.0) as u64 };
    for f in log {
        let Some(k) = sensors.iter().position(|(s, _)| s.id == f.id) else {
            continue;
        };
        summary.sensor_frames += 1;
        let (spec, _) = &sensors[k];
        let now_tick = read_tick(f.time);
        last_tick = last_tick.max(now_tick);
        let tick = match emission {
            Emission::Timestamp => ((f.time - t0) / period).floor().max(0.0) as u64,
            Emission::Counter => {
                let c = spec.counter.as_ref().expect("checked above");
                let modulus = 1u64 << c.size.min(63);
                let raw = c.get_raw(&f.data) % modulus;
                // The latest tick at or before this read with that counter value.
                let base = now_tick - now_tick % modulus;
                let t = base + raw;
                if t > now_tick { t.saturating_sub(modulus) } else { t }
            }
        };
        // Which messages this tick's observation needs: those whose node samples at it.
        let needed: Vec<bool> = sensors.iter().map(|(_, p)| tick.is_multiple_of(*p)).collect();
        let p = pending.entry(tick).or_insert_with(|| Pending {
            obs: vec![f32::NAN; obs_len],
            got: vec![false; sensors.len()],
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
            let mut p = pending.remove(&tick).expect("present");
            // Components of nodes that did not sample at this tick: their last values.
            for (x, h) in p.obs.iter_mut().zip(held.iter_mut()) {
                if x.is_nan() {
                    *x = *h;
                } else {
                    *h = *x;
                }
            }
            summary.observations += 1;
            arrivals.entry(read_tick(p.last)).or_default().push((tick, p.obs));
        }
    }
    summary.incomplete = pending.len();
    let end = arrivals.keys().next_back().copied().unwrap_or(0).max(last_tick);
    let ticks = (0..=end)
        .map(|t| ReplayTick { tick: t, frames: arrivals.remove(&t).unwrap_or_default() })
        .collect();
    Ok((ticks, summary))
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
}
