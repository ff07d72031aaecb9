//! The CAN bus: frame times exact to the bit, and simulated response times against the
//! worst-case analysis of Davis et al. (2007).

use firmware_sim::can::CanId;
use firmware_sim::can::bus::{MessageConfig, Payload};
use firmware_sim::can::frame::{
    classic_frame_bits, classic_stuffable_bits, classic_worst_case_bits, crc15, fd_frame_bits,
    stuff_count,
};
use firmware_sim::can::rta::{RtaMessage, response_times};
use firmware_sim::can::{BusConfig, CanBus, NodeConfig};
use firmware_sim::delay::{DelaySpec, delay_line};
use firmware_sim::rng::SimRng;

#[test]
fn stuffing_counts_by_hand() {
    // 5 ones: one stuff bit (a 0), which starts a run of zeros: 4 more data zeros complete it.
    let b = [true, true, true, true, true, false, false, false, false, false];
    assert_eq!(stuff_count(&b), 2);
    assert_eq!(stuff_count(&[true, false, true, false]), 0);
    assert_eq!(stuff_count(&[false; 34]), 6);
}

#[test]
fn id_zero_empty_frame_is_exact() {
    // SOF + 11 ID + RTR + IDE + r0 + 4 DLC = 19 dominant bits, and the CRC of all-zero bits
    // is zero: 34 zeros, stuffed after every 5th -> 6 stuff bits; + 13 trailing bits.
    let bits = classic_stuffable_bits(0, false, &[]);
    assert_eq!(bits.len(), 34);
    assert!(bits.iter().all(|b| !b));
    assert_eq!(crc15(&bits[..19]), 0);
    let f = classic_frame_bits(0, false, &[]);
    assert_eq!((f.nominal, f.stuff), (34 + 6 + 13, 6));
    // The 8-byte frame without stuffing is 111 bits and at most 135 (notes, Davis 2007).
    assert_eq!(classic_worst_case_bits(false, 8), 135);
    assert_eq!(classic_worst_case_bits(false, 0), 55);
    assert_eq!(classic_worst_case_bits(true, 8), 160);
}

#[test]
fn crc15_matches_a_bitwise_reference() {
    // Reference: polynomial division of the message (times x^15) by x^15+x^14+x^10+x^8+x^7+x^4+x^3+1.
    let mut rng = SimRng::new(4, 0);
    for _ in 0..200 {
        let n = 19 + rng.below(64) as usize;
        let bits: Vec<bool> = (0..n).map(|_| rng.chance(0.5)).collect();
        let mut reg: Vec<bool> = bits.clone();
        reg.extend([false; 15]);
        let poly = [
            true, true, false, false, false, true, false, true, true, false, false, true, true,
            false, false, true,
        ];
        for i in 0..n {
            if reg[i] {
                for (j, p) in poly.iter().enumerate() {
                    reg[i + j] ^= p;
                }
            }
        }
        let want = reg[n..].iter().fold(0u16, |acc, b| (acc << 1) | *b as u16);
        assert_eq!(crc15(&bits), want);
    }
}

#[test]
fn random_frames_never_exceed_the_worst_case_formula() {
    let mut rng = SimRng::new(1, 0);
    for _ in 0..5000 {
        let ext = rng.chance(0.5);
        let id = (rng.next_u64() as u32) & if ext { 0x1FFF_FFFF } else { 0x7FF };
        let s = rng.below(9) as usize;
        let data: Vec<u8> = (0..s).map(|_| rng.next_u64() as u8).collect();
        let f = classic_frame_bits(id, ext, &data);
        let base = if ext { 54 } else { 34 } + 8 * s as u32 + 13;
        assert!(
            f.nominal >= base && f.nominal <= classic_worst_case_bits(ext, s as u32),
            "{id:#x} {data:?}: {}",
            f.nominal
        );
    }
    // The searched worst payload stuffs far more than random data does (the formula itself is
    // an upper bound that real frames need not reach).
    let cfg = BusConfig::default();
    for id in [0x010u32, 0x555, 0x7F0] {
        let worst = firmware_sim::can::bus::worst_payload(&cfg, CanId::new(id, false), 8);
        let f = classic_frame_bits(id, false, &worst);
        eprintln!(
            "id {id:#x}: worst payload {worst:02x?} -> {} bits ({} stuff)",
            f.nominal, f.stuff
        );
        assert!(f.stuff >= 16, "{id:#x}: only {} stuff bits", f.stuff);
    }
}

#[test]
fn fd_frames_are_shorter_at_the_data_rate() {
    let data = [0xA5u8; 64];
    let f = fd_frame_bits(0x123, false, &data, true);
    // 64 data bytes = 512 bits plus ESI, DLC, stuff count, CRC-21 with 7 fixed stuff bits.
    let minimum = 1 + 4 + 512 + 4 + 21 + 7; // ESI, DLC, data, stuff count, CRC, fixed stuff
    assert!(f.data > minimum, "{f:?}"); // plus the CRC delimiter and dynamic stuff bits
    assert!(f.nominal < 40, "{f:?}");
    let slow = fd_frame_bits(0x123, false, &data, false);
    assert_eq!(slow.nominal, f.nominal + f.data);
    assert!(f.seconds(500e3, 2e6) < slow.seconds(500e3, 500e3) / 2.5);
}

/// The message set of the RTA test: 10 messages at 125 kbit/s, 85% worst-case load.
fn message_set(offsets: &[f64], payload: Payload) -> (BusConfig, Vec<RtaMessage>) {
    let periods_ms = [5.0, 5.0, 10.0, 10.0, 10.0, 20.0, 20.0, 50.0, 50.0, 100.0];
    let bitrate = 125_000.0;
    let c = classic_worst_case_bits(false, 8) as f64 / bitrate;
    let messages: Vec<MessageConfig> = periods_ms
        .iter()
        .enumerate()
        .map(|(i, p)| MessageConfig {
            name: format!("m{i}"),
            id: 0x10 + i as u32,
            period_us: p * 1000.0,
            offset_us: offsets[i],
            jitter_us: 0.0,
            bytes: 8,
            payload,
            deadline_us: None,
            extended: None,
            sender: None,
        })
        .collect();
    let rta = messages
        .iter()
        .map(|m| RtaMessage { id: CanId::new(m.id, false), c, t: m.period_us * 1e-6, j: 0.0 })
        .collect();
    // One sensor node that carries nothing keeps the bus happy about observation sizes.
    let cfg = BusConfig {
        bitrate,
        messages,
        nodes: vec![NodeConfig {
            name: "none".into(),
            id: 0x700,
            signals: 0,
            phase_us: 0.0,
            mailboxes: 1,
            fifo: true,
            period_ticks: 1,
            extended: None,
            frames: Vec::new(),
        }],
        ..BusConfig::default()
    };
    (cfg, rta)
}

fn simulated_max(cfg: BusConfig, seconds: f64) -> Vec<(u32, f64)> {
    let mut bus = CanBus::new(cfg, 0, 3).unwrap();
    bus.advance_to(seconds);
    bus.message_stats()
        .iter()
        .map(|m| (m.id.id, m.response.iter().copied().fold(0.0, f64::max)))
        .collect()
}

#[test]
fn simulated_response_times_stay_within_the_analysis() {
    let (_, rta) = message_set(&[0.0; 10], Payload::Random);
    let bounds = response_times(&rta, 8e-6, 1.0);
    assert!(bounds.iter().all(|b| b.is_some()), "the set is schedulable");
    let mut rng = SimRng::new(11, 0);
    for trial in 0..5 {
        let offsets: Vec<f64> = (0..10).map(|_| rng.range(0.0, 5000.0)).collect();
        let (cfg, _) =
            message_set(&offsets, if trial % 2 == 0 { Payload::Random } else { Payload::Worst });
        for (i, (id, max)) in simulated_max(cfg, 5.0).iter().enumerate() {
            let bound = bounds[i].unwrap();
            assert!(*max <= bound + 1e-9, "trial {trial}: {id:#x} simulated {max} > bound {bound}");
        }
    }
}

/// The analysis again with each message's exact frame time for its fixed payload.
fn exact_analysis(cfg: &BusConfig, rta: &[RtaMessage]) -> Vec<Option<f64>> {
    let exact: Vec<RtaMessage> = rta
        .iter()
        .zip(&cfg.messages)
        .map(|(m, msg)| {
            let id = CanId::new(msg.id, false);
            let payload = firmware_sim::can::bus::worst_payload(cfg, id, msg.bytes);
            RtaMessage { c: cfg.timing().seconds(cfg.timing().frame_bits(id, &payload)), ..*m }
        })
        .collect();
    response_times(&exact, 1.0 / cfg.bitrate, 1.0)
}

#[test]
fn adversarial_phasing_reaches_the_bound() {
    // Critical instant: the lowest-priority frame starts at 0 and blocks; everything else is
    // released one bit later. Fixed worst-stuffing payloads.
    let mut offsets = vec![8.0; 10];
    offsets[9] = 0.0;
    let (cfg, rta) = message_set(&offsets, Payload::Worst);
    let formula = response_times(&rta, 8e-6, 1.0);
    let exact = exact_analysis(&cfg, &rta);
    let sim = simulated_max(cfg, 2.0);
    for (i, (id, max)) in sim.iter().enumerate().take(9) {
        let (f, e) = (formula[i].unwrap(), exact[i].unwrap());
        eprintln!(
            "{id:#x}: simulated {:.1} us, exact-C bound {:.1} us, formula-C bound {:.1} us",
            max * 1e6,
            e * 1e6,
            f * 1e6
        );
        assert!(*max <= f + 1e-9 && *max <= e + 1e-9, "{id:#x}: {max} above a bound");
        // The releases sit one bit after the blocker's start and the analysis adds tau_bit per
        // interference term, so a few bit times of slack remain.
        assert!(
            *max >= 0.995 * e,
            "{id:#x}: simulated {max} more than 0.5% below the exact bound {e}"
        );
        assert!(*max >= 0.9 * f, "{id:#x}: simulated {max} far below the formula bound {f}");
    }
}

/// 17 signals every 10 ms over 250 kbit/s (sensor frames about 45% of the bus, at the lowest
/// priorities) plus background traffic: busy enough that a node's frames of two ticks meet in
/// its mailboxes.
fn sensor_bus(fifo: bool, load: f64, seed: u64) -> (u64, usize, usize) {
    let cfg = BusConfig {
        bitrate: 250_000.0,
        background_load: load,
        // The sensors get the lowest priorities, so the background delays them the most.
        nodes: firmware_sim::delay::default_nodes(3, fifo)
            .into_iter()
            .enumerate()
            .map(|(i, n)| NodeConfig { id: 0x700 + 0x20 * i as u32, ..n })
            .collect(),
        ..BusConfig::default()
    };
    let mut line = delay_line(&DelaySpec::Can(Box::new(cfg)), 20, 0.01, 17, seed).unwrap();
    let mut delivered = 0;
    let mut out_of_order = 0;
    let mut last = None;
    for t in 0..2000u64 {
        line.emit(t, &[t as f32; 17]);
        for a in line.arrivals(t) {
            assert_eq!(a.obs, vec![a.tick as f32; 17], "values survive the bus");
            delivered += 1;
            if last.is_some_and(|l| a.tick < l) {
                out_of_order += 1;
            }
            last = Some(last.map_or(a.tick, |l: u64| l.max(a.tick)));
        }
    }
    (line.bus().unwrap().counters().reordered_frames, delivered, out_of_order)
}

#[test]
fn mailbox_reordering_only_without_fifo() {
    let (reordered, delivered, _) = sensor_bus(false, 0.5, 1);
    eprintln!("reordered {reordered}, delivered {delivered}");
    assert!(reordered > 0, "priority mailboxes reorder frames under load");
    assert!(delivered > 1900);
    let (reordered_fifo, _, _) = sensor_bus(true, 0.5, 1);
    assert_eq!(reordered_fifo, 0);
}

#[test]
fn same_seed_same_bus() {
    assert_eq!(sensor_bus(false, 0.5, 5), sensor_bus(false, 0.5, 5));
    assert_ne!(sensor_bus(false, 0.5, 5), sensor_bus(false, 0.5, 6));
}

#[test]
fn errors_drops_and_bus_off_lose_observations() {
    let cfg = BusConfig { bit_error_rate: 2e-3, drop_probability: 0.01, ..BusConfig::default() };
    let mut bus = CanBus::new(cfg, 17, 9).unwrap();
    let mut delivered = 0;
    for t in 0..500u64 {
        bus.emit(t, t as f64 * 0.01, &[1.0; 17]);
        delivered += bus.advance_to(t as f64 * 0.01 + 0.009).len();
    }
    let c = bus.counters();
    assert!(c.errors > 0 && c.dropped > 0, "{c:?}");
    assert!(c.bus_off_events > 0, "a 2e-3 bit error rate drives nodes bus-off: {c:?}");
    assert!(delivered < 500 && delivered > 0, "{delivered}");
}

#[test]
fn delay_specs_parse_and_refuse() {
    assert_eq!(DelaySpec::parse("fixed:3", 10).unwrap(), DelaySpec::Fixed(3));
    assert_eq!(DelaySpec::parse("uniform:0:10", 10).unwrap(), DelaySpec::Uniform(0, 10));
    assert_eq!(DelaySpec::parse("gauss:4:2", 10).unwrap(), DelaySpec::Gauss(4.0, 2.0));
    let DelaySpec::Can(c) = DelaySpec::parse("can:500k:load=0.6", 10).unwrap() else { panic!() };
    assert_eq!((c.bitrate, c.background_load), (500_000.0, 0.6));
    let DelaySpec::Can(c) = DelaySpec::parse("can:1m:fd:data=4m:ber=1e-6:fifo", 10).unwrap() else {
        panic!()
    };
    assert!(
        c.fd && c.payload_bytes == 64 && c.data_bitrate == 4e6 && c.nodes.iter().all(|n| n.fifo)
    );
    for bad in [
        "fixed:11",
        "uniform:5:2",
        "uniform:0:20",
        "gauss:1:-1",
        "gauss:100:1",
        "gauss:-3:1",
        "poisson:3",
        "can:fast",
        "can:500k:load=2",
        "can:500k:what",
        "fixed:x",
    ] {
        let e = DelaySpec::parse(bad, 10).unwrap_err();
        assert!(e.to_string().contains(bad), "{bad}: {e}");
    }
}

#[test]
fn iid_delays_follow_their_spec() {
    let mut line = delay_line(&DelaySpec::Uniform(2, 5), 10, 0.05, 1, 3).unwrap();
    let mut seen = std::collections::BTreeSet::new();
    for t in 0..3000u64 {
        line.emit(t, &[0.0]);
        for a in line.arrivals(t) {
            seen.insert(t - a.tick);
        }
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), vec![2, 3, 4, 5]);
    let mut line = delay_line(&DelaySpec::Gauss(3.0, 5.0), 6, 0.05, 1, 3).unwrap();
    for t in 0..2000u64 {
        line.emit(t, &[0.0]);
        for a in line.arrivals(t) {
            assert!(t - a.tick <= 6);
        }
    }
}

#[test]
fn slower_nodes_are_held_between_their_samples() {
    // Node "fast" carries signals 0..2 every tick, "slow" signals 2..4 every third tick.
    let node = |name: &str, id, period_ticks| NodeConfig {
        name: name.into(),
        id,
        signals: 2,
        phase_us: 0.0,
        mailboxes: 3,
        fifo: false,
        period_ticks,
        extended: None,
        frames: Vec::new(),
    };
    let cfg = BusConfig {
        nodes: vec![node("fast", 0x100, 1), node("slow", 0x200, 3)],
        ..BusConfig::default()
    };
    let mut bus = CanBus::new(cfg, 4, 0).unwrap();
    let mut got = Vec::new();
    for t in 0..9u64 {
        let v = t as f32;
        bus.emit(t, t as f64 * 0.01, &[v, v, 100.0 + v, 100.0 + v]);
        got.extend(bus.advance_to(t as f64 * 0.01 + 0.009));
    }
    assert_eq!(got.len(), 9, "every tick has the fast node's frame");
    for d in &got {
        let held = (d.tick / 3 * 3) as f32; // the slow node's last sample
        assert_eq!(
            d.obs,
            vec![d.tick as f32, d.tick as f32, 100.0 + held, 100.0 + held],
            "tick {}",
            d.tick
        );
    }
}

#[test]
fn base_ids_win_arbitration_over_extended_ids_with_the_same_first_bits() {
    let (base, ext) = (CanId::new(0x0C0, false), CanId::new(0x0300_0010, true));
    assert_eq!(ext.id >> 18, base.id, "same first 11 bits");
    assert!(base < ext && ext < CanId::new(0x0C1, false));
    assert!(CanId::new(0x0300_0010, true) < CanId::new(0x0300_0011, true));
    // On the bus, 11-bit and 29-bit messages released together (TOML `extended` per
    // message): the base frame goes first, the extended one waits for it.
    let cfg: BusConfig = toml::from_str(
        r#"
        bitrate = 125000
        [[nodes]]
        name = "none"
        id = 0x700
        [[messages]]
        name = "ext"
        id = 0x03000010
        extended = true
        period_us = 10000
        [[messages]]
        name = "base"
        id = 0x0C0
        period_us = 10000
        "#,
    )
    .unwrap();
    let mut bus = CanBus::new(cfg.clone(), 0, 0).unwrap();
    bus.advance_to(0.5);
    let stats = bus.message_stats();
    let worst = |id: CanId| {
        stats.iter().find(|s| s.id == id).unwrap().response.iter().copied().fold(0.0, f64::max)
    };
    let c = |id: CanId| cfg.timing().seconds(cfg.timing().frame_bits(id, &[0; 8]));
    assert!(worst(base) < c(base) + c(ext), "the base frame never waits for the extended one");
    assert!(worst(ext) > c(base), "the extended frame waits for the base one");
    // Without the per-message flag, 0x03000010 does not fit 11 bits: refused with the reason.
    let err = toml::from_str::<BusConfig>(
        &toml::to_string(&cfg).unwrap().replace("extended = true\n", ""),
    )
    .unwrap()
    .validate()
    .unwrap_err()
    .to_string();
    assert!(err.contains("0x3000010") && err.contains("0x7ff"), "{err}");
}

/// Every refusal of a bus config comes from one pass before the bus exists: `validate` for
/// the config alone (a message's period and length among them), `sensor_layout` for what
/// depends on the observation; `CanBus::new` refuses exactly what `sensor_layout` refuses.
#[test]
fn a_bus_config_is_checked_in_one_pass_before_the_bus_exists() {
    let with_message = |line: &str| {
        toml::from_str::<BusConfig>(&format!(
            "bitrate = 125000\n[[nodes]]\nname = \"s\"\nid = 0x100\n[[messages]]\nname = \"m\"\nid = 0x200\n{line}\n"
        ))
        .unwrap()
    };
    // Each bad field is named with its value (one message per check, not one for all).
    for (line, says) in [
        ("period_us = 0", "period_us = 0 must be finite and > 0"),
        ("period_us = -5", "period_us = -5 must be finite and > 0"),
        ("period_us = nan", "period_us = NaN must be finite and > 0"),
        ("period_us = inf", "period_us = inf must be finite and > 0"),
        // Shorter than its own 8-byte frame at 125 kbit/s (about 0.9 ms on the wire).
        ("period_us = 1", "period_us = 1 is shorter than its own frame"),
        ("period_us = 800", "period_us = 800 is shorter than its own frame"),
        ("period_us = 10000\nbytes = 9", "bytes = 9 does not fit one frame (at most 8)"),
        ("period_us = 10000\noffset_us = nan", "offset_us = NaN must be finite and >= 0"),
        ("period_us = 10000\njitter_us = -1", "jitter_us = -1 must be finite and >= 0"),
        ("period_us = 10000\ndeadline_us = 0", "deadline_us = 0 must be finite and > 0"),
        ("period_us = 10000\ndeadline_us = nan", "deadline_us = NaN must be finite and > 0"),
    ] {
        let err = with_message(line).validate().unwrap_err().to_string();
        assert!(err.starts_with("bus config: message m: ") && err.contains(says), "{line}: {err}");
        let bus = CanBus::new(with_message(line), 3, 0).err().map(|e| e.to_string());
        assert_eq!(bus.as_deref(), Some(err.as_str()), "{line}");
    }
    let twice: BusConfig = toml::from_str(
        "bitrate = 125000\n[[messages]]\nname = \"m\"\nid = 0x200\nperiod_us = 10000\n[[messages]]\nname = \"m\"\nid = 0x201\nperiod_us = 10000\n",
    )
    .unwrap();
    assert!(twice.validate().unwrap_err().to_string().contains("message m is listed twice"));
    let ok = with_message("period_us = 10000");
    ok.validate().unwrap();
    let layout = ok.sensor_layout(3).unwrap();
    assert_eq!(layout.len(), 1);
    assert_eq!(layout[0].signals, [0, 1, 2]);
    let ids: Vec<u32> = layout[0].frames.iter().map(|f| f.id.id).collect();
    assert_eq!(ids, [0x100, 0x101], "two f32 signals to a classic frame, consecutive IDs");
    // Observation-dependent: a node that carries 2 of 3 signals, and no nodes at all.
    let short: BusConfig =
        toml::from_str("bitrate = 125000\n[[nodes]]\nname = \"s\"\nid = 0x100\nsignals = 2\n")
            .unwrap();
    short.validate().unwrap();
    let err = short.sensor_layout(3).unwrap_err().to_string();
    assert!(err.contains("carry 2 signals, the observation has 3 (component 2"), "{err}");
    assert_eq!(CanBus::new(short, 3, 0).err().map(|e| e.to_string()), Some(err));
    // More signals declared than the observation has: refused, naming the node.
    let over: BusConfig = toml::from_str(
        "bitrate = 125000\n[[nodes]]\nname = \"a\"\nid = 0x100\nsignals = 9\n[[nodes]]\nname = \"b\"\nid = 0x110\nsignals = 9\n",
    )
    .unwrap();
    let err = over.sensor_layout(17).unwrap_err().to_string();
    assert!(err.contains("node `b` declares 9 signals, but the observation's 17 leave 8"), "{err}");
    assert!(over.sensor_layout(18).is_ok());
    let none: BusConfig = toml::from_str("bitrate = 125000\nnodes = []\n").unwrap();
    assert!(none.sensor_layout(0).unwrap().is_empty());
    assert!(none.sensor_layout(1).unwrap_err().to_string().contains("`nodes = []`"));
}
