//! Worst-case response-time analysis of CAN messages (Davis, Burns, Bril, Lukkien, "Controller
//! Area Network (CAN) schedulability analysis: refuted, revisited and revised", Real-Time
//! Systems 35, 2007), for fixed-priority non-preemptive arbitration without errors.
//!
//! For message m (lower ID = higher priority) with worst-case frame time `C_m`, period `T_m`
//! and release jitter `J_m`: blocking `B_m = max C_k` over lower-priority k; the level-m
//! busy period `t = B_m + sum_{k in hep(m)} ceil((t + J_k) / T_k) C_k`; `Q_m =
//! ceil((t + J_m) / T_m)` instances; for each `q < Q_m`, the queuing delay
//! `w = B_m + q C_m + sum_{k in hp(m)} ceil((w + J_k + tau_bit) / T_k) C_k`, and the response
//! time `R_m = max_q (J_m + w(q) - q T_m + C_m)`.

/// One message of the set.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RtaMessage {
    /// CAN ID (its arbitration priority orders the set).
    pub id: crate::can::frame::CanId,
    /// Worst-case transmission time C, seconds.
    pub c: f64,
    /// Period T, seconds.
    pub t: f64,
    /// Release jitter J, seconds.
    pub j: f64,
}

/// Worst-case response time of every message (same order as `msgs`), or `None` for one
/// whose busy period does not end within `horizon` seconds (unschedulable).
pub fn response_times(msgs: &[RtaMessage], tau_bit: f64, horizon: f64) -> Vec<Option<f64>> {
    msgs.iter().map(|m| response_time(m, msgs, tau_bit, horizon)).collect()
}

fn response_time(m: &RtaMessage, all: &[RtaMessage], tau_bit: f64, horizon: f64) -> Option<f64> {
    let hp: Vec<&RtaMessage> = all.iter().filter(|k| k.id < m.id).collect();
    let b = all.iter().filter(|k| k.id > m.id).map(|k| k.c).fold(0.0, f64::max);
    // Level-m busy period (hep = hp plus m itself).
    let mut t = m.c;
    loop {
        let next = b + hp.iter().chain([&m]).map(|k| ((t + k.j) / k.t).ceil() * k.c).sum::<f64>();
        if next > horizon {
            return None;
        }
        if (next - t).abs() < 1e-15 {
            break;
        }
        t = next;
    }
    let instances = ((t + m.j) / m.t).ceil().max(1.0) as usize;
    let mut worst: f64 = 0.0;
    for q in 0..instances {
        let qf = q as f64;
        let mut w = b + qf * m.c;
        loop {
            let next = b
                + qf * m.c
                + hp.iter().map(|k| ((w + k.j + tau_bit) / k.t).ceil() * k.c).sum::<f64>();
            if next > horizon {
                return None;
            }
            if (next - w).abs() < 1e-15 {
                break;
            }
            w = next;
        }
        worst = worst.max(m.j + w - qf * m.t + m.c);
    }
    Some(worst)
}
