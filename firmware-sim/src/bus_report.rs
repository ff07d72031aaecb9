//! `firmware-sim bus`: a bus load and schedulability analysis. Runs the configured bus (sensor
//! observations every control period plus every other message) for a while and reports, for
//! every configured CAN ID (starved ones too, with 0 frames), response times (from the
//! frame's actual, jittered release to the end of its successful transmission: min, mean,
//! p99, max), the worst-case bound of the classic analysis (Davis et al. 2007, worst-case
//! stuffing, one buffer per message, no errors; measured from the *nominal* release, so it
//! includes the release jitter), the deadline (the period unless the TOML gives
//! `deadline_us`) and a verdict; then per-node figures (frames, errors, bus-off, error
//! counter) and bus-wide load, errors, drops and reorderings.

use crate::can::bus::{BusCounters, NodeStats};
use crate::can::frame::classic_worst_case_bits;
use crate::can::rta::{RtaMessage, response_times};
use crate::can::{BusConfig, CanBus};
use crate::rng::SimRng;
use serde::Serialize;

/// One CAN ID's figures.
#[derive(Clone, Debug, Serialize)]
pub struct MessageRow {
    /// CAN ID (hex: 3 digits for 11-bit IDs, 8 for 29-bit).
    pub id: String,
    /// 29-bit identifier.
    pub extended: bool,
    /// Message name (the DBC's, or the TOML's; sensor frames of the native layout are
    /// `<node>_<k>`, generated background messages `bg<k>`).
    pub name: String,
    /// Payload bytes.
    pub bytes: usize,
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
    /// Worst-case bound of the analysis from the nominal release (release jitter included),
    /// microseconds (None: the analysis finds no bound, the message is unschedulable).
    pub bound_us: Option<f64>,
    /// Deadline after each release, microseconds (the period unless configured).
    pub deadline_us: f64,
    /// No frame of this ID got through in the whole run.
    pub starved: bool,
    /// The analysis bounds the response time within the deadline, and every observed
    /// response met it, and frames got through.
    pub schedulable: bool,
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
    /// Per-ID rows, by priority: every configured message, starved ones included.
    pub messages: Vec<MessageRow>,
    /// Per-node figures.
    pub nodes: Vec<NodeStats>,
    /// Bus-wide counters.
    pub counters: BusCounters,
    /// Messages of an imported network left out of the simulation (event-driven), and why.
    pub skipped: Vec<crate::can::SkippedMessage>,
    /// Where the configuration came from (DBC and mapping files), if imported.
    pub source: Option<String>,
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
    let worst_c = |id: crate::can::frame::CanId, bytes: usize| -> f64 {
        if config.fd {
            let worst = crate::can::bus::worst_payload(&config, id, bytes);
            // FD: the exact frame of the most-stuffed payload (the analysis of classic CAN's
            // bit formula does not carry over to FD).
            let timing = config.timing();
            timing.seconds(timing.frame_bits(id, &worst))
        } else {
            classic_worst_case_bits(id.extended, bytes as u32) as f64 * tau
        }
    };
    // The periodic message set as the analysis sees it: every configured message.
    let stats = bus.message_stats();
    let configured = bus.configured_messages();
    let sensor_period = |node: &str| -> f64 {
        let ticks = config.nodes.iter().find(|n| n.name == node).map_or(1, |n| n.period_ticks);
        period * ticks as f64
    };
    let mut set = Vec::new();
    let mut deadlines = Vec::new();
    for m in &configured {
        let explicit = config.messages.iter().find(|e| e.can_id(config.extended_ids) == m.id);
        let (t, j, bytes, deadline) = match explicit {
            Some(e) => {
                let t = e.period_us * 1e-6;
                (t, e.jitter_us * 1e-6, e.bytes, e.deadline_us.map_or(t, |d| d * 1e-6))
            }
            None if !m.sensor => {
                let k: usize = m.node.trim_start_matches("bg").parse().unwrap_or(0);
                let t = crate::can::bus::background_period(&config, k);
                (t, config.background_jitter * t, 8, t)
            }
            None => {
                let t = sensor_period(&m.node);
                (t, 0.0, m.bytes, t)
            }
        };
        set.push(RtaMessage { id: m.id, c: worst_c(m.id, bytes), t, j });
        deadlines.push(deadline);
    }
    let bounds = response_times(&set, tau, 10.0);
    let messages = configured
        .iter()
        .zip(&bounds)
        .zip(&deadlines)
        .map(|((m, b), deadline)| {
            let st = stats.iter().find(|s| s.id == m.id);
            let mut r = st.map_or(Vec::new(), |s| s.response.clone());
            r.sort_by(f64::total_cmp);
            let mean = r.iter().sum::<f64>() / r.len().max(1) as f64;
            let frames = st.map_or(0, |s| s.frames);
            let max = r.last().copied().unwrap_or(f64::NAN);
            let starved = frames == 0;
            let schedulable = !starved && max <= *deadline && b.is_some_and(|b| b <= *deadline);
            MessageRow {
                id: m.id.label(),
                extended: m.id.extended,
                name: m.name.clone(),
                bytes: m.bytes,
                node: m.node.clone(),
                frames,
                min_us: r.first().copied().unwrap_or(f64::NAN) * 1e6,
                mean_us: if starved { f64::NAN } else { mean * 1e6 },
                p99_us: percentile(&r, 0.99) * 1e6,
                max_us: max * 1e6,
                bound_us: b.map(|b| b * 1e6),
                deadline_us: deadline * 1e6,
                starved,
                schedulable,
            }
        })
        .collect();
    let counters = bus.counters().clone();
    Ok(BusReport {
        seconds: ticks as f64 * period,
        measured_load: counters.busy_seconds / (ticks as f64 * period),
        skipped: config.skipped.clone(),
        source: config.source.clone(),
        config,
        messages,
        nodes: bus.node_stats(),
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
    if let Some(src) = &r.source {
        s.push_str(&format!("network: {src}\n"));
    }
    s.push_str(&format!(
        "{:<10} {:<16} {:<12} {:>8} {:>9} {:>9} {:>9} {:>9} {:>11} {:>11} {:>7}\n",
        "id",
        "message",
        "node",
        "frames",
        "min us",
        "mean us",
        "p99 us",
        "max us",
        "bound us",
        "deadline us",
        "sched."
    ));
    for m in &r.messages {
        let bound = m.bound_us.map_or("none".to_string(), |b| format!("{b:.1}"));
        let flag = match m.bound_us {
            _ if m.starved => "  STARVED",
            Some(b) if m.max_us > b + 1e-6 => "  > bound",
            _ => "",
        };
        s.push_str(&format!(
            "{:<10} {:<16} {:<12} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>11} {:>11.1} {:>7}{flag}\n",
            m.id,
            m.name,
            m.node,
            m.frames,
            m.min_us,
            m.mean_us,
            m.p99_us,
            m.max_us,
            bound,
            m.deadline_us,
            if m.schedulable { "yes" } else { "NO" }
        ));
    }
    s.push_str("response times from each frame's actual (jittered) release; bounds from the nominal release, so they include the release jitter\n");
    for k in &r.skipped {
        s.push_str(&format!(
            "skipped    {:<16} {:<12} {} ({})\n",
            k.name, k.sender, k.reason, k.id
        ));
    }
    s.push_str(&format!(
        "{:<16} {:>9} {:>7} {:>8} {:>8} {:>4}\n",
        "node", "frames", "errors", "bus-off", "max TEC", "TEC"
    ));
    for n in r.nodes.iter().filter(|n| n.frames_ok > 0 || n.errors > 0 || !n.name.starts_with("bg"))
    {
        s.push_str(&format!(
            "{:<16} {:>9} {:>7} {:>8} {:>8} {:>4}\n",
            n.name, n.frames_ok, n.errors, n.bus_off_events, n.max_tec, n.tec
        ));
    }
    let k = &r.counters;
    s.push_str(&format!(
        "frames ok {}, error frames {}, dropped {}, refused by a full transmit queue {}, bus-off events {} ({} frames discarded), reordered in mailboxes {}, stuff bits/frame {:.2}\n",
        k.frames_ok,
        k.errors,
        k.dropped,
        k.tx_queue_full,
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
