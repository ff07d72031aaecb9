//! `firmware-sim can-table`: a CAN node's signal table, generated from the user's DBC and
//! mapping file as Rust constants of [`filter_core::can`]'s types, so that the node decodes
//! the sensor frames and encodes the actuator frames exactly as the simulator does.
//!
//! The sensor messages are what [`DbcNetwork::bus_config`] takes from the DBC (with every
//! refusal of the importer: unknown or multiplexed signals, signals outside their payload,
//! cycle times that are not whole control periods, ...), in the simulator's order; the
//! actuator messages are the mapping's `action` signals, which must be sent by a
//! `controller` node. The table names the network's bitrate and every sensor ID (for the
//! node's acceptance filters).

use super::dbc::{DbcNetwork, codec, sender};
use super::signal::{SignalCodec, ValueKind};
use crate::error::SimError;
use can_dbc::{MultiplexIndicator, Signal};

/// One actuator message of the table: its ID and `(action index, codec)` pairs.
#[derive(Clone, Debug, PartialEq)]
pub struct ActuatorSpec {
    /// Message name.
    pub name: String,
    /// Identifier.
    pub id: super::CanId,
    /// Payload bytes.
    pub bytes: usize,
    /// Action signals.
    pub signals: Vec<(usize, SignalCodec)>,
}

/// The mapping's actuator messages for `act_len` action components (none when the mapping
/// names no `action`).
pub fn actuators(net: &DbcNetwork, act_len: usize) -> Result<Vec<ActuatorSpec>, SimError> {
    let (dbc, map) = (&net.dbc, &net.map);
    let bad = |m: String| SimError::BadNetwork(format!("{}: {m}", net.source));
    if map.action.is_empty() {
        return Ok(Vec::new());
    }
    if map.action.len() != act_len {
        return Err(bad(format!(
            "the mapping names {} action signals, the task's action has {act_len}",
            map.action.len()
        )));
    }
    let mut out: Vec<ActuatorSpec> = Vec::new();
    for (i, path) in map.action.iter().enumerate() {
        let (mname, sname) = path.split_once('.').ok_or_else(|| {
            bad(format!("action[{i}] = `{path}`: write it as \"Message.Signal\""))
        })?;
        let m = dbc
            .messages
            .iter()
            .find(|m| m.name == mname)
            .ok_or_else(|| bad(format!("action[{i}]: the DBC has no message `{mname}`")))?;
        let s: &Signal =
            m.signals.iter().find(|s| s.name == sname).ok_or_else(|| {
                bad(format!("action[{i}]: message {mname} has no signal `{sname}`"))
            })?;
        if s.multiplexer_indicator != MultiplexIndicator::Plain {
            return Err(bad(format!(
                "action[{i}] = {path} is multiplexed, which is not supported"
            )));
        }
        if map.action[..i].contains(path) {
            return Err(bad(format!("action[{i}] = {path} is listed twice")));
        }
        let from = sender(m);
        if !map.controller.contains(&from) {
            return Err(bad(format!(
                "action[{i}] = {path}: message {mname} is sent by {from}, not by a controller node ({})",
                map.controller.join(", ")
            )));
        }
        let c = codec(dbc, m, s);
        if !c.fits(m.size as usize) {
            return Err(bad(format!(
                "action[{i}] = {path} does not fit its {}-byte payload",
                m.size
            )));
        }
        match out.iter_mut().find(|a| a.name == m.name) {
            Some(a) => a.signals.push((i, c)),
            None => out.push(ActuatorSpec {
                name: m.name.clone(),
                id: super::dbc::can_id(m.id),
                bytes: m.size as usize,
                signals: vec![(i, c)],
            }),
        }
    }
    Ok(out)
}

/// A `f64` as a Rust literal that reads back to the same bits.
fn lit(v: f64) -> String {
    let s = format!("{v:?}");
    if s.contains(['.', 'e', 'E']) || s.contains("inf") || s.contains("NaN") { s } else { s + ".0" }
}

fn signal(c: &SignalCodec) -> String {
    let kind = match c.kind {
        ValueKind::Unsigned => "Unsigned",
        ValueKind::Signed => "Signed",
        ValueKind::Float32 => "Float32",
        ValueKind::Float64 => "Float64",
    };
    format!(
        "Signal::new({}, {}, {}, SignalKind::{kind}, {}, {}).with_range({}, {})",
        c.start_bit,
        c.size,
        c.little_endian,
        lit(c.factor),
        lit(c.offset),
        lit(c.min),
        lit(c.max)
    )
}

/// The table as Rust source for a task of `obs_len` observations and `act_len` actions at a
/// control period of `period` seconds; `command` is written into its header.
pub fn generate(
    net: &DbcNetwork,
    obs_len: usize,
    act_len: usize,
    period: f64,
    command: &str,
) -> Result<String, SimError> {
    let cfg = net.bus_config(obs_len, period)?;
    let acts = actuators(net, act_len)?;
    let sensors: Vec<&super::signal::SensorFrameSpec> =
        cfg.nodes.iter().flat_map(|n| n.frames.iter()).collect();
    let printable = |s: &str| crate::printable::escaped(s).replace("*/", "* /");
    let mut out = format!(
        "// The signal table of a CAN node, generated by `{}` from {}:\n\
         // do not edit; generate it again when the DBC or the mapping changes.\n\
         use filter_core::can::{{ActuatorMessage, SensorMessage, Signal, SignalKind}};\n\n\
         /// The network's bitrate, bit/s.\n\
         pub const BITRATE: u32 = {};\n\
         /// The control period, microseconds.\n\
         pub const PERIOD_US: u32 = {};\n\
         /// Observation components the sensor messages carry.\n\
         pub const OBS_LEN: usize = {obs_len};\n\
         /// Action components the actuator messages carry (0: the mapping names none).\n\
         pub const ACT_LEN: usize = {};\n\n",
        printable(command),
        printable(&net.source),
        cfg.bitrate.round() as u64,
        (period * 1e6).round() as u64,
        if acts.is_empty() { 0 } else { act_len },
    );
    out += "/// The sensor messages, in the simulator's order (each observation component once).\n";
    out += "pub static SENSORS: [SensorMessage; ";
    out += &format!("{}] = [\n", sensors.len());
    for s in &sensors {
        out += &format!(
            "    // {}\n    SensorMessage {{\n        id: {:#x},\n        extended: {},\n        bytes: {},\n        signals: &[\n",
            printable(&s.name),
            s.id.id,
            s.id.extended,
            s.bytes
        );
        for slot in &s.slots {
            out += &format!(
                "            ({}, {}), // {}\n",
                slot.obs,
                signal(&slot.codec),
                printable(&slot.codec.name)
            );
        }
        out += "        ],\n";
        match &s.counter {
            Some(c) => out += &format!("        counter: Some({}),\n", signal(c)),
            None => out += "        counter: None,\n",
        }
        out += "    },\n";
    }
    out += "];\n\n/// The actuator messages (the mapping's `action` signals).\n";
    out += &format!("pub static ACTUATORS: [ActuatorMessage; {}] = [\n", acts.len());
    for a in &acts {
        out += &format!(
            "    // {}\n    ActuatorMessage {{\n        id: {:#x},\n        extended: {},\n        bytes: {},\n        signals: &[\n",
            printable(&a.name),
            a.id.id,
            a.id.extended,
            a.bytes
        );
        for (i, c) in &a.signals {
            out += &format!("            ({i}, {}), // {}\n", signal(c), printable(&c.name));
        }
        out += "        ],\n    },\n";
    }
    out += "];\n";
    Ok(out)
}
