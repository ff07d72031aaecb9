//! DBC networks: import (IDs of both formats, senders, cycle times, skipped event-driven
//! messages), signal encoding bit for bit against cantools, candump logs that can-utils'
//! log2asc reads, and the round trip run --log-candump -> replay --candump.

use firmware_sim::can::dbc::{can_id, codec};
use firmware_sim::can::signal::{SensorFrameSpec, ValueKind};
use firmware_sim::candump::{Emission, format_log, read_log, ticks_from_log};
use firmware_sim::closed_loop::{RunConfig, run_recorded};
use firmware_sim::delay::{DbcNetwork, DelaySpec};
use firmware_sim::rng::SimRng;
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn network(name: &str) -> (PathBuf, DbcNetwork) {
    let dbc = root().join("firmware-sim/networks").join(format!("{name}.dbc"));
    let net = DbcNetwork::load(&dbc, None).unwrap();
    (dbc, net)
}

#[test]
fn both_networks_import_with_their_ids_senders_and_periods() {
    let (_, hc) = network("half-cheetah");
    let cfg = hc.bus_config(17, 0.05).unwrap();
    assert_eq!(cfg.nodes.len(), 3);
    assert_eq!(cfg.nodes.iter().map(|n| n.frames.len()).sum::<usize>(), 6);
    assert!(cfg.nodes.iter().all(|n| n.period_ticks == 1));
    let names: Vec<&str> = cfg.messages.iter().map(|m| m.name.as_str()).collect();
    assert_eq!(names, ["ActuatorCmd", "PowerStatus"]);
    assert_eq!(cfg.messages[1].period_us, 10_000.0);
    assert_eq!(cfg.skipped.len(), 1);
    assert_eq!(cfg.skipped[0].name, "Diagnostics");
    // The built-in preset is the same network.
    let DelaySpec::CanDbc(preset) = DelaySpec::parse("can:example-half-cheetah", 10).unwrap()
    else {
        panic!("not a DBC network")
    };
    let p = preset.bus_config(17, 0.05).unwrap();
    assert_eq!((p.nodes, p.messages), (cfg.nodes.clone(), cfg.messages.clone()));

    let (_, v) = network("vehicle");
    let cfg = v.bus_config(17, 0.05).unwrap();
    let ext = cfg.nodes.iter().flat_map(|n| &n.frames).filter(|f| f.id.extended).count();
    assert_eq!(ext, 3, "three of the six sensor messages have 29-bit IDs");
    assert!(cfg.messages.iter().any(|m| m.extended == Some(true)));
    assert!(cfg.messages.iter().any(|m| m.extended == Some(false)));
    assert_eq!(cfg.skipped.len(), 3);
    assert_eq!(
        cfg.messages.iter().find(|m| m.name == "AirbagStatus").unwrap().deadline_us,
        Some(2000.0)
    );
    // The wrong observation size, a cycle time that is no multiple of the period, a
    // misspelt signal: one clear error each.
    assert!(v.bus_config(11, 0.05).unwrap_err().to_string().contains("observation has 11"));
    assert!(
        v.bus_config(17, 0.03).unwrap_err().to_string().contains("whole number of control periods")
    );
    let mut bad = v.clone();
    bad.map.observation[3] = "RearJoints.BShinn".into();
    assert!(bad.bus_config(17, 0.05).unwrap_err().to_string().contains("no signal `BShinn`"));
}

/// A random physical value the signal can carry (in its range when it has one).
fn value(rng: &mut SimRng, c: &firmware_sim::can::signal::SignalCodec) -> f64 {
    match c.kind {
        ValueKind::Float32 => rng.range(-1e4, 1e4) as f32 as f64,
        ValueKind::Float64 => rng.range(-1e6, 1e6),
        _ => {
            let (lo, hi) = if c.min < c.max {
                (c.min, c.max)
            } else {
                let n = c.size as i32;
                let (rlo, rhi) = if c.kind == ValueKind::Signed {
                    (-(2f64.powi(n - 1)), 2f64.powi(n - 1) - 1.0)
                } else {
                    (0.0, 2f64.powi(n) - 1.0)
                };
                (rlo * c.factor + c.offset, rhi * c.factor + c.offset)
            };
            match rng.below(6) {
                0 => lo,
                1 => hi,
                // A rounding tie where the factor makes one exact.
                2 => (lo + (rng.below(16) as f64 + 0.5) * c.factor).min(hi),
                _ => rng.range(lo, hi),
            }
        }
    }
}

#[test]
fn signal_encoding_equals_cantools_bit_for_bit() {
    let python = root().join(".deps/venv/bin/python");
    assert!(python.exists(), "{}: run scripts/setup.sh (it installs cantools)", python.display());
    let tmp = tempfile::tempdir().unwrap();
    let mut total = 0;
    for name in ["half-cheetah", "vehicle"] {
        let (path, net) = network(name);
        let mut rng = SimRng::new(7, 0xCA7);
        let mut cases = Vec::new();
        for m in &net.dbc.messages {
            for _ in 0..150 {
                let mut data = vec![0u8; m.size as usize];
                let mut values = serde_json::Map::new();
                let mut decoded = serde_json::Map::new();
                for s in &m.signals {
                    let c = codec(&net.dbc, m, s);
                    let v = value(&mut rng, &c);
                    c.encode(v, &mut data);
                    values.insert(s.name.clone(), serde_json::json!(v));
                }
                for s in &m.signals {
                    decoded.insert(
                        s.name.clone(),
                        serde_json::json!(codec(&net.dbc, m, s).decode(&data)),
                    );
                }
                let hex: String = data.iter().map(|b| format!("{b:02x}")).collect();
                cases.push(serde_json::json!({"message": m.name, "values": values, "data": hex, "decoded": decoded}));
            }
        }
        total += cases.len();
        let spec = tmp.path().join(format!("{name}.json"));
        std::fs::write(&spec, serde_json::json!({"dbc": path, "cases": cases}).to_string())
            .unwrap();
        let o = Command::new(&python)
            .arg(root().join("scripts/cantools-check.py"))
            .arg(&spec)
            .output()
            .unwrap();
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(o.status.success(), "{name}: {out}{}", String::from_utf8_lossy(&o.stderr));
        assert!(out.contains(", 0 mismatches"), "{out}");
    }
    assert!(total > 3000, "{total}");
}

#[test]
fn clamped_and_quantised_values_are_what_the_ecu_sends() {
    let (_, net) = network("half-cheetah");
    let m = net.dbc.messages.iter().find(|m| m.name == "BodyPose").unwrap();
    let z = codec(&net.dbc, m, m.signals.iter().find(|s| s.name == "RootZ").unwrap());
    let mut d = [0u8; 8];
    z.encode(12.0, &mut d); // above the range: the maximum
    assert!((z.decode(&d) - 3.2767).abs() < 1e-12);
    z.encode(0.123456, &mut d); // quantised to the 1e-4 step
    assert!((z.decode(&d) - 0.1235).abs() < 1e-12);
    z.encode(f64::NAN, &mut d); // no reading: raw 0, not garbage
    assert_eq!(z.decode(&d), 0.0);
}

fn quick_logged_run(
    delay: &str,
    seed: u64,
) -> (firmware_sim::closed_loop::RunSummary, Vec<firmware_sim::closed_loop::Episode>) {
    let cfg = RunConfig {
        seed,
        log_bus: true,
        time_limit: Some(200),
        ..RunConfig::new("half-cheetah", delay, 10).unwrap()
    };
    let blob = firmware_sim::models::default_blob(17, 6);
    let (s, _, eps) = run_recorded(&blob, &cfg).unwrap();
    (s, eps)
}

#[test]
fn a_logged_run_decodes_back_to_what_the_controller_received() {
    for name in ["half-cheetah", "vehicle"] {
        let (path, net) = network(name);
        let spec = format!("can:{}", path.display());
        let (summary, eps) = quick_logged_run(&spec, 3);
        assert!(summary.bus_log.len() > 1000);
        assert!(summary.bus_log.iter().any(|f| f.id.extended) == (name == "vehicle"));
        // Through the text format and back.
        let tmp = tempfile::tempdir().unwrap();
        let log = tmp.path().join("bus.log");
        std::fs::write(&log, format_log(&summary.bus_log, "can0")).unwrap();
        let frames = read_log(&log).unwrap();
        assert_eq!(frames.len(), summary.bus_log.len());
        let cfg = net.bus_config(17, 0.05).unwrap();
        let sensors: Vec<(SensorFrameSpec, u64)> = cfg
            .nodes
            .iter()
            .flat_map(|n| n.frames.iter().map(move |f| (f.clone(), n.period_ticks)))
            .collect();
        let (ticks, report) =
            ticks_from_log(&frames, &sensors, 17, 0.05, cfg.control_offset, 0.0, Emission::Counter)
                .unwrap();
        let ep = &eps[0];
        // Every observation arrives at the tick the closed loop used it, with the values the
        // DBC encoding carries (the sent f32 quantised and clamped).
        let mut seen = 0;
        for t in &ticks {
            for (emitted, obs) in &t.frames {
                let e = *emitted as usize;
                assert_eq!(
                    ep.delays[e],
                    Some((t.tick - emitted) as u32),
                    "{name}: obs {e} arrival"
                );
                for (spec, _) in &sensors {
                    let data = spec.encode(*emitted, &ep.obs[e]);
                    for s in &spec.slots {
                        assert_eq!(
                            obs[s.obs],
                            s.codec.decode(&data) as f32,
                            "{name}: obs {e}[{}]",
                            s.obs
                        );
                    }
                }
                seen += 1;
            }
        }
        let delivered = ep.delays.iter().filter(|d| d.is_some()).count();
        assert_eq!(seen, delivered, "{name}: {report:?}");
        assert!(
            ep.delays.iter().flatten().any(|d| *d > 0),
            "{name}: the test should see some delays"
        );
        // Timestamps instead of counters lose the delays: every frame lands in its period.
        let (by_time, _) = ticks_from_log(
            &frames,
            &sensors,
            17,
            0.05,
            cfg.control_offset,
            0.0,
            Emission::Timestamp,
        )
        .unwrap();
        assert!(by_time.iter().flat_map(|t| &t.frames).count() >= delivered - 5);
    }
    // The IDs in the log are what the DBC says (standard and extended).
    let id = can_id(can_dbc::MessageId::Extended(0x18FF1001));
    assert_eq!(id.hex(), "18FF1001");
}

#[test]
fn log2asc_reads_what_we_write() {
    let (path, _) = network("vehicle");
    let (summary, _) = quick_logged_run(&format!("can:{}", path.display()), 1);
    let tmp = tempfile::tempdir().unwrap();
    let log = tmp.path().join("bus.log");
    let asc = tmp.path().join("bus.asc");
    std::fs::write(&log, format_log(&summary.bus_log, "can0")).unwrap();
    let o = Command::new("log2asc")
        .arg("-I")
        .arg(&log)
        .arg("-O")
        .arg(&asc)
        .arg("can0")
        .output()
        .unwrap_or_else(|e| {
            panic!("log2asc: {e} (Debian's can-utils: scripts/setup.sh installs it)")
        });
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&asc).unwrap();
    let frames: Vec<&str> = text.lines().filter(|l| l.contains(" Rx ")).collect();
    assert_eq!(frames.len(), summary.bus_log.len(), "{}", &text[..text.len().min(600)]);
    // ASC marks extended IDs with a trailing x.
    assert!(frames.iter().any(|l| l.contains("18FF1001x")), "{}", frames[..5].join("\n"));
    assert!(frames.iter().any(|l| l.split_whitespace().nth(2) == Some("130")));
}

fn sim(args: &[&str], dir: &Path) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(
        o.status.success(),
        "{args:?}: {}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn run_log_candump_and_replay_candump_agree_tick_by_tick() {
    // (network, bus messages listed, skipped): both example networks through run, replay
    // --candump and bus.
    for (name, listed, skipped) in [("half-cheetah", 20, 1), ("vehicle", 20, 3)] {
        let tmp = tempfile::tempdir().unwrap();
        let d = tmp.path();
        let net = root().join(format!("firmware-sim/networks/{name}.dbc"));
        let blob = root().join("models/half-cheetah-da-uniform-0-10.blob");
        let (net, blob) = (net.to_str().unwrap(), blob.to_str().unwrap());
        let delay = format!("can:{net}");
        sim(
            &[
                "run",
                "--model",
                blob,
                "--delay",
                &delay,
                "--episodes",
                "1",
                "--seed",
                "4",
                "--quiet",
                "--out",
                "run",
                "--log-candump",
                "bus.log",
            ],
            d,
        );
        let out = sim(
            &[
                "replay",
                "--candump",
                "bus.log",
                "--dbc",
                net,
                "--model",
                blob,
                "--max-delay",
                "10",
                "--seed",
                "4",
                "--out",
                "beliefs.jsonl",
            ],
            d,
        );
        assert!(out.contains("emission ticks from the counter signal"), "{out}");
        let steps = std::fs::read_to_string(d.join("run/steps.csv")).unwrap();
        let mut lines = steps.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').collect();
        let col = |n: &str| header.iter().position(|h| *h == n).unwrap();
        let (accepted, lag, action) = (col("accepted"), col("kappa_lag"), col("action_0"));
        let replayed: Vec<serde_json::Value> = std::fs::read_to_string(d.join("beliefs.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let mut irregular = 0;
        for (t, row) in lines.enumerate() {
            let f: Vec<&str> = row.split(',').collect();
            let r = &replayed[t];
            let ok = r["receipts"].as_array().unwrap().iter().filter(|x| *x == "accepted").count();
            assert_eq!(ok.to_string(), f[accepted], "{name} tick {t}: frames accepted");
            let kappa = r["kappa"].as_u64().unwrap();
            assert_eq!(
                (t as u64).saturating_sub(kappa).to_string(),
                f[lag],
                "{name} tick {t}: kappa"
            );
            // The same frames at the same ticks give the same belief, so the same action: the
            // replay's normalised action mapped to HalfCheetah's actuator range [-1, 1] as
            // filter-core's to_actuator does, against the run's first actuator command.
            let a = r["action"][0].as_f64().unwrap() as f32;
            let (lo, hi) = (-1.0f32, 1.0f32);
            let actuator = lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo);
            assert_eq!(
                actuator,
                f[action].parse::<f64>().unwrap() as f32,
                "{name} tick {t}: action"
            );
            // A late observation leaves one tick without a frame and gives the next two.
            irregular += (ok != 1) as usize;
        }
        assert!(irregular > 10, "{name}: {irregular} ticks without exactly one frame");
        // The bus report of the same network, as JSON: names, ID formats, skipped messages.
        sim(&["bus", "--dbc", net, "--seconds", "2", "--json", "bus.json"], d);
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(d.join("bus.json")).unwrap()).unwrap();
        let msgs = j["messages"].as_array().unwrap();
        assert_eq!(msgs.len(), listed, "{name}");
        assert_eq!(j["skipped"].as_array().unwrap().len(), skipped, "{name}");
        if name == "vehicle" {
            assert!(msgs.iter().any(|m| m["id"] == "0x18ff1001"
                && m["extended"] == true
                && m["name"] == "ChassisPose"));
        }
    }
}

/// The network's meaning is checked after parsing: each bad DBC or mapping is refused with
/// one line naming the message, signal or field (and the shipped networks pass).
#[test]
fn dbc_and_mapping_semantics_are_checked() {
    use firmware_sim::can::dbc::{bus_config, parse};
    let dbc = firmware_sim::can::dbc::EXAMPLE_HALF_CHEETAH_DBC;
    let map = firmware_sim::can::dbc::EXAMPLE_HALF_CHEETAH_MAP;
    let cfg = |d: &str, m: &str| -> Result<(), String> {
        let (dbc, map) = parse(d, "net.dbc", m, "net.map.toml").map_err(|e| e.to_string())?;
        bus_config(&dbc, &map, 17, 0.05, "net").map(|_| ()).map_err(|e| e.to_string())
    };
    cfg(dbc, map).unwrap();
    // A UTF-8 byte-order mark is accepted.
    cfg(&format!("\u{feff}{dbc}"), map).unwrap();
    let d = |from: &str, to: &str| {
        assert!(dbc.contains(from), "{from}");
        dbc.replacen(from, to, 1)
    };
    let m = |from: &str, to: &str| {
        assert!(map.contains(from), "{from}");
        map.replacen(from, to, 1)
    };
    let cases: Vec<(&str, String, String, &str)> = vec![
        (
            "overlap",
            d("SG_ RootPitch : 16|16@1-", "SG_ RootPitch : 8|16@1-"),
            map.into(),
            "RootZ and RootPitch overlap",
        ),
        (
            "duplicate signal",
            d("SG_ RootPitch : 16|16@1-", "SG_ RootZ : 16|16@1-"),
            map.into(),
            "two signals named RootZ",
        ),
        (
            "factor 0",
            d("(0.001,0) [-32.768|32.767] \"m/s\"", "(0,0) [-32.768|32.767] \"m/s\""),
            map.into(),
            "factor 0",
        ),
        ("cycle 10.5", d("BO_ 128 10;", "BO_ 128 10.5;"), map.into(), "GenMsgCycleTime"),
        (
            "cycle 1e20",
            d("BO_ 128 10;", "BO_ 128 100000000000000000000;"),
            map.into(),
            "GenMsgCycleTime",
        ),
        ("cycle -10", d("BO_ 128 10;", "BO_ 128 -10;"), map.into(), "GenMsgCycleTime"),
        (
            "undeclared sender",
            d("BO_ 128 PowerStatus: 8 PowerECU", "BO_ 128 PowerStatus: 8 PowrECU"),
            map.into(),
            "sender PowrECU is not declared",
        ),
        (
            "sensor Vector__XXX",
            d("BO_ 257 BodyPose: 8 BodyIMU", "BO_ 257 BodyPose: 8 Vector__XXX"),
            map.into(),
            "BodyPose has no sender",
        ),
        (
            "controller sends sensor data",
            d("BO_ 257 BodyPose: 8 BodyIMU", "BO_ 257 BodyPose: 8 Controller"),
            map.into(),
            "sent by the controller node",
        ),
        (
            "no controller",
            dbc.into(),
            m("controller = [\"Controller\"]", "controller = []"),
            "names no controller",
        ),
        (
            "counter missing",
            dbc.into(),
            m("counter = \"Counter\"", "counter = \"NoCounter\""),
            "counter = \"NoCounter\"",
        ),
        (
            "counter empty",
            dbc.into(),
            m("counter = \"Counter\"", "counter = \"\""),
            "counter = \"\"",
        ),
        (
            "deadline 0",
            dbc.into(),
            format!("{map}\n[deadline_us]\nPowerStatus = 0\n"),
            "[deadline_us] PowerStatus = 0",
        ),
        (
            "deadline negative",
            dbc.into(),
            format!("{map}\n[deadline_us]\nPowerStatus = -100\n"),
            "[deadline_us]",
        ),
        (
            "deadline nan",
            dbc.into(),
            format!("{map}\n[deadline_us]\nPowerStatus = nan\n"),
            "[deadline_us]",
        ),
        (
            "phase past the period",
            dbc.into(),
            m("BodyIMU = 0", "BodyIMU = 1e12"),
            "[phase_us] BodyIMU",
        ),
        (
            "mailboxes 0",
            dbc.into(),
            format!("{map}\n[mailboxes]\nBodyIMU = 0\n"),
            "[mailboxes] BodyIMU = 0",
        ),
    ];
    let cases = [
        cases,
        vec![
            (
                "ID beyond 29 bits",
                d("BO_ 128 PowerStatus", "BO_ 4294967295 PowerStatus"),
                map.into(),
                "BO_ 4294967295 is not a CAN ID",
            ),
            (
                "11-bit ID beyond 0x7FF",
                d("BO_ 128 PowerStatus", "BO_ 2048 PowerStatus"),
                map.into(),
                "BO_ 2048 is not a CAN ID",
            ),
            (
                "ID after a tab",
                d("BO_ 128 PowerStatus", "BO_\t4294967295 PowerStatus"),
                map.into(),
                "BO_ 4294967295 is not a CAN ID",
            ),
            (
                "signal past the payload of a message that is not a sensor's",
                d("SG_ BatteryVoltage : 0|32@1-", "SG_ BatteryVoltage : 40|32@1-"),
                map.into(),
                "signal PowerStatus.BatteryVoltage: bits 40|32@1 reach bit 64, past the message's 8 bytes",
            ),
            (
                "Motorola signal past the payload",
                d("SG_ Counter : 63|8@0+", "SG_ Counter : 63|16@0+"),
                map.into(),
                "signal RearLegPos.Counter: bits 63|16@0 reach bit 71",
            ),
            (
                "start bit 2^32 (0 when narrowed to 32 bits)",
                d("SG_ BatteryVoltage : 0|32@1-", "SG_ BatteryVoltage : 4294967296|32@1-"),
                map.into(),
                "start bit 4294967296 is past the message's 8 bytes",
            ),
            (
                "length 2^32 + 8 (8 when narrowed to 32 bits)",
                d("SG_ BatteryVoltage : 0|32@1-", "SG_ BatteryVoltage : 0|4294967304@1-"),
                map.into(),
                "signal PowerStatus.BatteryVoltage: 4294967304 bits long",
            ),
            (
                "length 0",
                d("SG_ BatteryVoltage : 0|32@1-", "SG_ BatteryVoltage : 0|0@1-"),
                map.into(),
                "0 bits long",
            ),
            (
                "a 16-bit signal typed as a 32-bit float",
                format!("{dbc}\nSIG_VALTYPE_ 128 Current : 1;\n"),
                map.into(),
                "signal PowerStatus.Current: SIG_VALTYPE_ makes it a 32-bit float, but it is 16 bits long",
            ),
            (
                "0-byte message with signals",
                d("BO_ 128 PowerStatus: 8 PowerECU", "BO_ 128 PowerStatus: 0 PowerECU"),
                map.into(),
                "message PowerStatus has 0 bytes but declares signal BatteryVoltage",
            ),
            (
                "more than 64 bytes",
                d("BO_ 128 PowerStatus: 8 PowerECU", "BO_ 128 PowerStatus: 65 PowerECU"),
                map.into(),
                "message PowerStatus has 65 bytes; a CAN FD frame carries at most 64",
            ),
            (
                "two messages with one ID, one of them event-driven",
                d(
                    "BO_ 128 PowerStatus: 8 PowerECU",
                    "BO_ 128 PowerStatus: 8 PowerECU\n SG_ Spare : 0|8@1+ (1,0) [0|0] \"\" Controller\n\nBO_ 128 PowerDiag: 8 PowerECU",
                ),
                map.into(),
                "messages PowerStatus and PowerDiag have one ID, 0x080",
            ),
            (
                "two messages with one name",
                d("BO_ 512 ActuatorCmd:", "BO_ 512 PowerStatus:"),
                map.into(),
                "two messages are named PowerStatus",
            ),
            (
                "multiplexed signal over its multiplexor",
                d(
                    "SG_ BatteryVoltage : 0|32@1-",
                    "SG_ Mode M : 0|8@1+ (1,0) [0|255] \"\" Controller\n SG_ BatteryVoltage m0 : 4|32@1-",
                ),
                map.into(),
                "message PowerStatus: signals Mode and BatteryVoltage overlap (both use bit 4)",
            ),
            (
                "multiplexed signals of one value over each other",
                d(
                    "SG_ BatteryVoltage : 0|32@1-",
                    "SG_ Mode M : 0|8@1+ (1,0) [0|255] \"\" Controller\n SG_ Load m1 : 8|16@1+ (1,0) [0|0] \"A\" Controller\n SG_ BatteryVoltage m1 : 16|32@1-",
                ),
                map.into(),
                "signals Load and BatteryVoltage overlap (both use bit 16)",
            ),
            (
                "the rolling counter as an observation",
                dbc.into(),
                m("\"BodyPose.RootZ\"", "\"BodyPose.Counter\""),
                "observation[0] = BodyPose.Counter is the rolling counter",
            ),
        ],
    ]
    .concat();
    for (case, dbc_text, map_text, want) in cases {
        let e = cfg(&dbc_text, &map_text).expect_err(case);
        assert!(e.contains(want), "{case}: {e}");
        assert!(!e.contains('\n'), "{case}: more than one line: {e}");
    }
    // Multiplexed signals of different multiplexor values share bits by design, and Vector's
    // pseudo-message of independent signals has 0 bytes and signals: both accepted.
    cfg(
        &d(
            "SG_ StateOfCharge : 48|8@1+",
            "SG_ Mode M : 48|2@1+ (1,0) [0|3] \"\" Controller\n SG_ Load m1 : 50|6@1+ (1,0) [0|0] \"A\" Controller\n SG_ StateOfCharge m0 : 50|6@1+",
        ),
        map,
    )
    .unwrap();
    cfg(
        &d(
            "BO_ 128 PowerStatus",
            "BO_ 3221225472 VECTOR__INDEPENDENT_SIG_MSG: 0 Vector__XXX\n SG_ Spare : 0|8@1+ (1,0) [0|0] \"\" Vector__XXX\n\nBO_ 128 PowerStatus",
        ),
        map,
    )
    .unwrap();
    // A mapping's TOML error is one line too.
    let e = cfg(dbc, &format!("{map}\n[phase_us]\nBodyIMU = 1\n")).unwrap_err();
    assert!(e.contains("duplicate key") && !e.contains('\n'), "{e}");
    // A parser diagnostic is one printable line, whatever bytes the file holds.
    let e = cfg("\u{0}\u{1}BO_ garbage\nmore\n", map).unwrap_err();
    assert!(e.contains("not a DBC file") && !e.contains('\n') && !e.contains('\u{0}'), "{e}");
    let e = cfg("\u{1}BO_ garbage\nmore\n", map).unwrap_err();
    assert!(e.contains("not a DBC file") && !e.contains('\n') && !e.contains('\u{1}'), "{e}");
    // More messages than one bus carries: refused before any per-message work.
    let many: String = (0..2049)
        .map(|i| {
            format!(
                "BO_ {} Extra{i}: 8 PowerECU\n SG_ V : 0|8@1+ (1,0) [0|255] \"\" Controller\n",
                0x8001_0000u32 + i
            )
        })
        .collect();
    let e = cfg(&dbc.replacen("BO_ ", &format!("{many}\nBO_ "), 1), map).unwrap_err();
    assert!(e.contains("2058 messages; one network has at most 2048"), "{e}");
    // A UTF-16 file (NUL beside every ASCII letter) is named as such.
    let utf16: String = dbc.chars().flat_map(|c| [c, '\0']).collect();
    let e = cfg(&utf16, map).unwrap_err();
    assert!(e.contains("a NUL byte at offset 1 (UTF-16?"), "{e}");
}

/// The parser's refusal says where and why in one line (not just its `--> 7:8` marker), and
/// an attribute value is written as the DBC writes it (not as Rust's `Int(-10)`).
#[test]
fn dbc_refusals_say_where_and_why_in_the_dbcs_own_terms() {
    let text = "VERSION \"\"\n\nBU_: A B\n\nBO_ 256 M: 8 A\n SG_ S : 0|8@1+ (1,0) [0|255] \"\" B\n SG_ T : oops\n";
    let e = firmware_sim::can::dbc::parse_dbc(text, "bad.dbc").unwrap_err().to_string();
    assert!(e.contains("line 7, column") && e.contains("expected"), "{e}");
    assert_eq!(e.lines().count(), 1, "{e}");
}

#[test]
fn a_bad_cycle_time_is_quoted_as_the_dbc_writes_it() {
    let dir = tempfile::tempdir().unwrap();
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("networks");
    let text = std::fs::read_to_string(root.join("vehicle.dbc")).unwrap();
    let map = root.join("vehicle.map.toml");
    let refusal = |from: &str, to: &str| {
        assert!(text.contains(from), "{from}");
        std::fs::write(dir.path().join("v.dbc"), text.replace(from, to)).unwrap();
        let net = firmware_sim::can::dbc::DbcNetwork::load(&dir.path().join("v.dbc"), Some(&map));
        net.and_then(|n| n.bus_config(17, 0.05)).err().map(|e| e.to_string()).unwrap_or_default()
    };
    let cycle = "BA_ \"GenMsgCycleTime\" BO_ 304 50;";
    let e = refusal(cycle, "BA_ \"GenMsgCycleTime\" BO_ 304 2.5;");
    assert!(e.contains("GenMsgCycleTime 2.5 is not a whole number"), "{e}");
    // What the parser accepts silently, refused in the line's own terms:
    let e = refusal(cycle, "BA_ \"GenMsgCycleTime\" BO_ 304 -10;");
    let want = "RearJoints: BA_ \"GenMsgCycleTime\" -10 is outside its BA_DEF_ range 0..10000";
    assert!(e.contains(want), "{e}");
    let e = refusal(cycle, &format!("{cycle}\nBA_ \"GenMsgCycleTime\" BO_ 304 100;"));
    assert!(e.contains("RearJoints: BA_ \"GenMsgCycleTime\" is given 2 times"), "{e}");
    let e = refusal(cycle, &format!("{cycle}\nBA_ \"GenMsgCycleTime\" BO_ 999 50;"));
    assert!(e.contains("names message 999, which no BO_ defines"), "{e}");
    let e = refusal(cycle, &format!("{cycle}\nVAL_ 304 NoSuchSignal 0 \"off\" 1 \"on\" ;"));
    assert!(e.contains("VAL_ names signal NoSuchSignal of message RearJoints"), "{e}");
}

#[test]
fn a_signal_range_with_its_minimum_above_its_maximum_is_refused() {
    let text = "VERSION \"\"\n\nBU_: A B\n\nBO_ 256 M: 8 A\n SG_ S : 0|8@1+ (1,0) [10|5] \"\" B\n";
    let e = firmware_sim::can::dbc::parse_dbc(text, "r.dbc").unwrap_err().to_string();
    assert!(e.contains("signal M.S: its range [10|5] has the minimum above the maximum"), "{e}");
}
