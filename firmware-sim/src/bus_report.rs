//! `firmware-sim bus`: a bus load analysis. Runs the configured bus (sensor observations every
//! control period plus every other message) for a while and reports, per CAN ID, response
//! times (release to end of successful transmission: min, mean, p99, max) beside the
//! worst-case bound of the classic analysis (Davis et al. 2007, worst-case stuffing, one
//! buffer per message, no errors), and bus-wide load, errors, drops and reorderings.

use crate::can::bus::BusCounters;
use crate::can::frame::{classic_worst_case_bits, fd_frame_bits};
use crate::can::rta::{RtaMessage, response_times};
use crate::can::{BusConfig, CanBus};
use crate::rng::SimRng;
use serde::Serialize;

/// One CAN ID's figures.
#[derive(Clone, Debug, Serialize)]
pub struct MessageRow {
    /// CAN ID.
    pub id: String,
    /// Sending node.
    pub node: String,
    /// Frames received.
    pub frames: u64,
    /// Response time minimum, microseconds.
    pub min_us: f64,
    /// Mean.
    pub mean_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// Maximum.
    pub max_us: f64,
    /// Worst-case bound of the analysis, microseconds (None: unschedulable or not periodic).
    pub bound_us: Option<f64>,
}

/// The whole report.
#[derive(Clone, Debug, Serialize)]
pub struct BusReport {
    /// Simulated seconds.
    pub seconds: f64,
    /// Configuration used.
    pub config: BusConfig,
    /// Measured load: busy time / time.
    pub measured_load: f64,
    /// Per-ID rows, by priority.
    pub messages: Vec<MessageRow>,
    /// Bus-wide counters.
    pub counters: BusCounters,
    /// Observations completed / emitted.
    pub observations_delivered: u64,
    /// Observations emitted.
    pub observations_emitted: u64,
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let rank = (p * (sorted.len() - 1) as f64).round() as usize;
    sorted[rank.min(sorted.len() - 1)]
}

/// Runs the analysis: observations of `obs_len` signals every `period` seconds.
pub fn analyse(
    config: BusConfig,
    seconds: f64,
    obs_len: usize,
    period: f64,
    seed: u64,
) -> Result<BusReport, crate::SimError> {
    let mut bus = CanBus::new(config.clone(), obs_len, seed)?;
    let mut rng = SimRng::new(seed, 7);
    let ticks = (seconds / period).floor() as u64;
    let mut delivered = 0u64;
    for t in 0..ticks {
        let obs: Vec<f32> = (0..obs_len).map(|_| rng.range(-5.0, 5.0) as f32).collect();
        bus.emit(t, t as f64 * period, &obs);
        delivered += bus.advance_to((t + 1) as f64 * period).len() as u64;
    }
    let tau = 1.0 / config.bitrate;
    let worst_c = |id: u32, bytes: usize| -> f64 {
        if config.fd {
            let worst = crate::can::bus::worst_payload(&config, id, bytes);
            // FD: the exact frame of the most-stuffed payload (the analysis of classic CAN's
            // bit formula does not carry over to FD).
            let f = fd_frame_bits(
                id,
                config.extended_ids,
                &worst,
                config.data_bitrate > config.bitrate,
            );
            f.seconds(config.bitrate, config.data_bitrate)
        } else {
            classic_worst_case_bits(config.extended_ids, bytes as u32) as f64 * tau
        }
    };
    // The periodic message set as the analysis sees it.
    let stats = bus.message_stats();
    let mut set = Vec::new();
    let per = config.payload_bytes;
    for st in &stats {
        let explicit = config.messages.iter().find(|m| m.id == st.id);
        let (t, j, bytes) = match explicit {
            Some(m) => (m.period_us * 1e-6, m.jitter_us * 1e-6, m.bytes),
            None if st.node.starts_with("bg") => {
                let k: usize = st.node.trim_start_matches("bg").parse().unwrap_or(0);
                let t = crate::can::bus::background_period(&config, k);
                (t, config.background_jitter * t, 8)
            }
            None => (period, 0.0, per),
        };
        set.push(RtaMessage { id: st.id, c: worst_c(st.id, bytes), t, j });
    }
    let bounds = response_times(&set, tau, 10.0);
    let messages = stats
        .iter()
        .zip(&bounds)
        .map(|(st, b)| {
            let mut r = st.response.clone();
            r.sort_by(f64::total_cmp);
            let mean = r.iter().sum::<f64>() / r.len().max(1) as f64;
            MessageRow {
                id: format!("{:#05x}", st.id),
                node: st.node.clone(),
                frames: st.frames,
                min_us: r.first().copied().unwrap_or(f64::NAN) * 1e6,
                mean_us: mean * 1e6,
                p99_us: percentile(&r, 0.99) * 1e6,
                max_us: r.last().copied().unwrap_or(f64::NAN) * 1e6,
                bound_us: b.map(|b| b * 1e6),
            }
        })
        .collect();
    let counters = bus.counters().clone();
    Ok(BusReport {
        seconds: ticks as f64 * period,
        measured_load: counters.busy_seconds / (ticks as f64 * period),
        config,
        messages,
        counters,
        observations_delivered: delivered,
        observations_emitted: ticks,
    })
}

/// The report as a table.
pub fn report_text(r: &BusReport) -> String {
    let c = &r.config;
    let mut s = format!(
        "bus: {} kbit/s{}, {} s simulated, measured load {:.1}% (background target {:.0}%)\n",
        c.bitrate / 1e3,
        if c.fd {
            format!(" CAN FD (data {} kbit/s)", c.data_bitrate / 1e3)
        } else {
            String::new()
        },
        r.seconds,
        100.0 * r.measured_load,
        100.0 * c.background_load
    );
    s.push_str(&format!(
        "{:<7} {:<10} {:>8} {:>9} {:>9} {:>9} {:>9} {:>11}\n",
        "id", "node", "frames", "min us", "mean us", "p99 us", "max us", "bound us"
    ));
    for m in &r.messages {
        let bound = m.bound_us.map_or("unsched.".to_string(), |b| format!("{b:.1}"));
        let flag = match m.bound_us {
            Some(b) if m.max_us > b + 1e-6 => "  > bound",
            _ => "",
        };
        s.push_str(&format!(
            "{:<7} {:<10} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>11}{flag}\n",
            m.id, m.node, m.frames, m.min_us, m.mean_us, m.p99_us, m.max_us, bound
        ));
    }
    let k = &r.counters;
    s.push_str(&format!(
        "frames ok {}, error frames {}, dropped {}, bus-off events {} ({} frames discarded), reordered in mailboxes {}, stuff bits/frame {:.2}\n",
        k.frames_ok,
        k.errors,
        k.dropped,
        k.bus_off_events,
        k.bus_off_discarded,
        k.reordered_frames,
        k.stuff_bits as f64 / k.frames_ok.max(1) as f64
    ));
    s.push_str(&format!(
        "observations delivered {} of {}\n",
        r.observations_delivered, r.observations_emitted
    ));
    s.push_str("bounds: worst-case response-time analysis, worst-case stuffing, one buffer per message, no errors; sensor frames share mailboxes, so priority inversion can exceed them\n");
    s
}
