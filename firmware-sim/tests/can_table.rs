//! The CAN node's signal table (`firmware-sim can-table`, `filter-core/can-node/src/signals.rs`)
//! against the simulator's own decoder: the committed table is what the generator writes from
//! the vehicle network's DBC; its signals decode and encode every payload bit for bit as
//! firmware-sim's codecs do (Intel and Motorola, signed and unsigned, counters); and on a
//! candump log of a closed-loop run the node's assembler (counter unwrap, decode, completion)
//! gives the same observations at the same ticks as `replay --candump`'s decoder, across the
//! counter's wraps.

use filter_core::can::{Assembler, unwrap_counter};
use firmware_sim::can::dbc::DbcNetwork;
use firmware_sim::can::signal::SensorFrameSpec;
use firmware_sim::rng::SimRng;
use std::path::{Path, PathBuf};

#[allow(dead_code)]
mod table {
    include!("../../filter-core/can-node/src/signals.rs");
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

const COMMAND: &str =
    "firmware-sim can-table firmware-sim/networks/vehicle.dbc --task half-cheetah";

fn network() -> DbcNetwork {
    DbcNetwork::load(&root().join("firmware-sim/networks/vehicle.dbc"), None).unwrap()
}

fn sensor_specs(net: &DbcNetwork) -> Vec<SensorFrameSpec> {
    let cfg = net.bus_config(17, 0.05).unwrap();
    cfg.nodes.iter().flat_map(|n| n.frames.iter().cloned()).collect()
}

#[test]
fn the_committed_table_is_what_the_generator_writes() {
    // The header names the files as given on the command line, from the root.
    let mut net = network();
    net.source =
        "firmware-sim/networks/vehicle.dbc with firmware-sim/networks/vehicle.map.toml".into();
    let text = firmware_sim::can::table::generate(&net, 17, 6, 0.05, COMMAND).unwrap();
    let committed =
        std::fs::read_to_string(root().join("filter-core/can-node/src/signals.rs")).unwrap();
    assert_eq!(
        text, committed,
        "filter-core/can-node/src/signals.rs is stale: run `{COMMAND} --out filter-core/can-node/src/signals.rs` from the root"
    );
}

#[test]
fn every_signal_decodes_and_encodes_as_the_simulator_does() {
    let net = network();
    let specs = sensor_specs(&net);
    assert_eq!(specs.len(), table::SENSORS.len());
    let mut rng = SimRng::new(3, 0);
    let mut checked = 0;
    for (spec, node) in specs.iter().zip(&table::SENSORS) {
        assert_eq!(
            (spec.id.id, spec.id.extended, spec.bytes),
            (node.id, node.extended, node.bytes as usize)
        );
        let pairs: Vec<_> =
            spec.slots.iter().map(|s| (s.obs, &s.codec)).zip(node.signals.iter()).collect();
        assert_eq!(pairs.len(), spec.slots.len());
        for _ in 0..500 {
            let data: Vec<u8> = (0..spec.bytes).map(|_| rng.below(256) as u8).collect();
            for ((obs, codec), (i, signal)) in &pairs {
                assert_eq!(*obs, usize::from(*i));
                assert_eq!(codec.get_raw(&data), signal.get_raw(&data), "{}", codec.name);
                assert_eq!(codec.decode(&data).to_bits(), signal.decode(&data).to_bits());
                // Values across and beyond the range (the clamps), and exact halves.
                let v = (rng.uniform() * 2.6 - 1.3) * codec.max.abs().max(1.0);
                let (mut a, mut b) = (data.clone(), data.clone());
                codec.encode(v, &mut a);
                signal.encode(v, &mut b);
                assert_eq!(a, b, "{} = {v}", codec.name);
                let half = (rng.below(2000) as f64 - 1000.0 + 0.5) * codec.factor;
                codec.encode(half, &mut a);
                signal.encode(half, &mut b);
                assert_eq!(a, b, "{} = {half}", codec.name);
                checked += 1;
            }
            if let (Some(c), Some(n)) = (&spec.counter, &node.counter) {
                assert_eq!(c.get_raw(&data), n.get_raw(&data));
            }
        }
        assert_eq!(spec.counter.is_some(), node.counter.is_some());
    }
    assert!(specs.iter().any(|s| s.slots.iter().any(|x| !x.codec.little_endian)), "Motorola");
    assert!(checked >= 17 * 500);
    // The actuator frame: the mapping's six torques, as the DBC places them.
    assert_eq!(table::ACTUATORS.len(), 1);
    let cmd = net.dbc.messages.iter().find(|m| m.name == "ControllerCmd").unwrap();
    assert_eq!(table::ACTUATORS[0].id, firmware_sim::can::dbc::can_id(cmd.id).id);
    let action = [0.5f32, -0.25, 1.0, -1.0, 0.0, 0.125];
    let mut node = [0u8; 8];
    table::ACTUATORS[0].encode(&action, &mut node);
    let mut sim = [0u8; 8];
    for (k, s) in cmd.signals.iter().enumerate() {
        firmware_sim::can::dbc::codec(&net.dbc, cmd, s).encode(action[k] as f64, &mut sim);
    }
    assert_eq!(node, sim);
}

#[test]
fn a_candump_log_assembles_as_replay_decodes_it() {
    let net = network();
    let delay = format!("can:{}", root().join("firmware-sim/networks/vehicle.dbc").display());
    let cfg = firmware_sim::closed_loop::RunConfig {
        episodes: 1,
        seed: 2,
        log_bus: true,
        ..firmware_sim::closed_loop::RunConfig::new("half-cheetah", &delay, 10).unwrap()
    };
    let (summary, _) =
        firmware_sim::closed_loop::run(&firmware_sim::models::default_blob(17, 6), &cfg).unwrap();
    let text = firmware_sim::candump::format_log(&summary.bus_log, "can0");
    let log: Vec<_> =
        text.lines().filter_map(|l| firmware_sim::candump::parse_line(l).unwrap()).collect();
    let (period, offset) = (0.05, net.map.bus.control_offset);
    let sensors: Vec<(SensorFrameSpec, u64)> =
        sensor_specs(&net).into_iter().map(|s| (s, 1)).collect();
    let (ticks, _) = firmware_sim::candump::ticks_from_log(
        &log,
        &sensors,
        17,
        period,
        offset,
        0.0,
        firmware_sim::candump::Emission::Counter,
    )
    .unwrap();
    let want: Vec<(u64, u64, Vec<u32>)> = ticks
        .iter()
        .flat_map(|t| {
            t.frames.iter().map(|(e, o)| (t.tick, *e, o.iter().map(|v| v.to_bits()).collect()))
        })
        .collect();
    // The node: each frame read at the first control read at or after it.
    let mut node = Assembler::<17, 16>::new(&table::SENSORS);
    let mut got = Vec::new();
    for f in &log {
        let now = ((f.time / period) - offset).ceil().max(0.0) as u64;
        if let Some((e, o)) = node.push(f.id.id, f.id.extended, &f.data, now).unwrap() {
            got.push((now, e, o.iter().map(|v| v.to_bits()).collect::<Vec<_>>()));
        }
    }
    got.sort();
    let mut want = want;
    want.sort();
    assert!(want.len() > 900, "{} observations", want.len());
    assert!(want.iter().any(|(_, e, _)| *e > 256), "the 8-bit counter wraps");
    assert_eq!(got, want);
    assert_eq!(node.given_up(), 0);
    // The counter rule itself, at a wrap: raw 250 read at tick 1,030 was sampled at 1,018.
    assert_eq!(unwrap_counter(250, 8, 1030), Some(1018));
}

/// The node's whole control tick (`filter_core::can::Node`: frames in through the
/// assembler, the filter, the actor, the actuator and status frames out) on the candump log
/// of a closed-loop run gives the same action at every tick as `replay --candump` of that
/// log, bit for bit; its actuator frames carry those actions as the DBC encodes them.
#[test]
fn the_node_loop_acts_as_the_replay_does() {
    let net = network();
    let tmp = tempfile::tempdir().unwrap();
    let delay = format!("can:{}", root().join("firmware-sim/networks/vehicle.dbc").display());
    let cfg = firmware_sim::closed_loop::RunConfig {
        episodes: 1,
        seed: 5,
        log_bus: true,
        time_limit: Some(400),
        ..firmware_sim::closed_loop::RunConfig::new("half-cheetah", &delay, 10).unwrap()
    };
    let blob = firmware_sim::models::default_blob(17, 6);
    let (summary, _) = firmware_sim::closed_loop::run(&blob, &cfg).unwrap();
    let text = firmware_sim::candump::format_log(&summary.bus_log, "can0");
    let log: Vec<_> =
        text.lines().filter_map(|l| firmware_sim::candump::parse_line(l).unwrap()).collect();
    let (period, offset) = (0.05, net.map.bus.control_offset);
    let sensors: Vec<(SensorFrameSpec, u64)> =
        sensor_specs(&net).into_iter().map(|s| (s, 1)).collect();
    let (ticks, _) = firmware_sim::candump::ticks_from_log(
        &log,
        &sensors,
        17,
        period,
        offset,
        0.0,
        firmware_sim::candump::Emission::Counter,
    )
    .unwrap();
    let out = tmp.path().join("beliefs.jsonl");
    let path = tmp.path().join("bus.log");
    firmware_sim::replay::run_decoded(&blob, &path, ticks.into_iter().map(Ok), 10, &out, 0, None)
        .unwrap();
    let want: Vec<Vec<f32>> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            v["action"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
        })
        .collect();

    let model = filter_core::Model::<filter_core::RefModel>::from_blob(&blob).unwrap();
    let config = filter_core::FilterConfig { seed: 0, ..filter_core::FilterConfig::default() };
    let mut node = filter_core::can::Node::<_, 10, 17, 16>::new(
        &model,
        config,
        &table::SENSORS,
        &table::ACTUATORS,
        (0x7E0, false),
    )
    .unwrap();
    let read = |t: f64| ((t / period) - offset).ceil().max(0.0) as u64;
    let mut frames = log.iter().peekable();
    let mut got = Vec::new();
    let mut fused = 0;
    let mut out = [filter_core::can::Outgoing { id: 0, extended: false, len: 0, data: [0; 8] }; 4];
    for tick in 0..want.len() as u64 {
        while let Some(f) = frames.next_if(|f| read(f.time) <= tick) {
            if let filter_core::can::Arrival::Fused(_) =
                node.receive(f.id.id, f.id.extended, &f.data)
            {
                fused += 1;
            }
        }
        let (action, n) = node.tick(&mut out).unwrap();
        assert_eq!(n, 2, "the actuator frame and the status frame");
        let mut sim = [0u8; 8];
        for (k, s) in table::ACTUATORS[0].signals {
            s.encode(f64::from(action[usize::from(*k)]), &mut sim);
        }
        assert_eq!(out[0].data, sim);
        assert_eq!(out[1].id, 0x7E0);
        got.push(action.to_vec());
    }
    assert!(got.len() > 350 && fused > 350, "{} ticks, {fused} observations", got.len());
    let bits = |v: &Vec<Vec<f32>>| -> Vec<Vec<u32>> {
        v.iter().map(|a| a.iter().map(|x| x.to_bits()).collect()).collect()
    };
    assert_eq!(bits(&got), bits(&want));
}
