//! A CAN engineer's network: a DBC file (parsed by the `can-dbc` crate) plus a small mapping
//! file (TOML) turned into a bus configuration.
//!
//! - Messages keep their IDs (11-bit and 29-bit on one bus), lengths and senders; each
//!   sender is a node (its mailboxes, error counter and bus-off).
//! - Periods come from the message attribute `GenMsgCycleTime` (ms; the attribute default
//!   applies when a message has no value of its own).
//! - The mapping names the signal (`"Message.Signal"`) that carries each observation
//!   component; messages with such signals are sensor frames, encoded as the DBC says
//!   ([`super::signal`]), sampled at the control tick. A sensor message without a cycle
//!   time is sent on every sample; with one, every `cycle / control period` ticks (a whole
//!   number; all sensor messages of one sender share it).
//! - Every other message with a cycle time is periodic traffic (random payload of its
//!   length), including the controller's own (`controller = ["Node"]`: the controller's
//!   commands load the bus; the closed loop applies actions directly). Messages without a
//!   cycle time are event-driven and are not simulated; the report lists them as skipped.
//!
//! Mapping file:
//! ```toml
//! observation = ["BodyPose.RootZ", "BodyPose.RootPitch", "..."]  # one per component, in order
//! controller = ["Controller"]          # DBC nodes that are the controller
//! counter = "Counter"                  # optional: the rolling sampling-counter signal's name
//! [bus]                                # bus keys of the TOML format (bitrate, fd, ...)
//! bitrate = 500000
//! [phase_us]                           # optional: sampling phase per sensor node
//! BodyIMU = 0
//! [mailboxes]                          # optional: transmit mailboxes per sensor node (3)
//! [deadline_us]                        # optional: deadlines per message (default: period)
//! EngineData = 5000
//! ```

use super::config::{BusConfig, MessageConfig, NodeConfig, Payload, SkippedMessage};
use super::frame::CanId;
use super::signal::{SensorFrameSpec, SignalCodec, Slot, ValueKind};
use crate::error::SimError;
use can_dbc::{
    AttributeValue, ByteOrder, Dbc, Message, MessageId, MultiplexIndicator, NumericValue,
    SignalExtendedValueType, ValueType,
};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::Path;

/// The mapping file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DbcMap {
    /// `"Message.Signal"` carrying each observation component, in observation order.
    pub observation: Vec<String>,
    /// DBC nodes that are the controller; their messages are its own.
    #[serde(default)]
    pub controller: Vec<String>,
    /// `"Message.Signal"` carrying each action component, in action order: the actuator
    /// frames a controller node sends (`can-table`; the simulation does not read them).
    #[serde(default)]
    pub action: Vec<String>,
    /// Name of the rolling sampling-counter signal in sensor messages (emission tick modulo
    /// 2^length), if the network has one.
    pub counter: Option<String>,
    /// Bus settings (the bus TOML keys; nodes and messages come from the DBC).
    #[serde(default)]
    pub bus: BusConfig,
    /// Sampling phase of each sensor node, microseconds after the tick.
    #[serde(default)]
    pub phase_us: BTreeMap<String, f64>,
    /// Transmit mailboxes of each sensor node (default 3).
    #[serde(default)]
    pub mailboxes: BTreeMap<String, usize>,
    /// Deadlines of messages, microseconds (default: the period).
    #[serde(default)]
    pub deadline_us: BTreeMap<String, f64>,
    /// No mapping file: the DBC's message set analysed on its own (`bus --dbc NET.dbc`),
    /// with no observation and no controller. Never read from a file.
    #[serde(skip)]
    pub message_set_only: bool,
}

impl DbcMap {
    /// The mapping of a DBC analysed without a mapping file: no observation signals, no
    /// controller, the bus TOML's default settings. Every message with a cycle time is
    /// periodic traffic.
    pub fn message_set_only() -> DbcMap {
        DbcMap {
            observation: Vec::new(),
            controller: Vec::new(),
            action: Vec::new(),
            counter: None,
            bus: BusConfig { nodes: Vec::new(), ..BusConfig::default() },
            phase_us: BTreeMap::new(),
            mailboxes: BTreeMap::new(),
            deadline_us: BTreeMap::new(),
            message_set_only: true,
        }
    }
}

/// The shipped example network: HalfCheetah's 17 observations in six messages of three
/// sensor ECUs with rolling counters, the controller's command, a power ECU, a diagnostic
/// message without a cycle time.
pub const EXAMPLE_HALF_CHEETAH_DBC: &str = include_str!("../../networks/half-cheetah.dbc");
/// Its mapping file.
pub const EXAMPLE_HALF_CHEETAH_MAP: &str = include_str!("../../networks/half-cheetah.map.toml");

/// A DBC network and its mapping, as given to `can:NET.dbc`.
#[derive(Clone, Debug, PartialEq)]
pub struct DbcNetwork {
    /// The parsed DBC.
    pub dbc: can_dbc::Dbc,
    /// The mapping.
    pub map: DbcMap,
    /// The files (for reports): `net.dbc with net.map.toml`.
    pub source: String,
}

impl DbcNetwork {
    /// The mapping file a DBC has when none is named: `<dbc without .dbc>.map.toml`.
    pub fn default_map(dbc: &Path) -> std::path::PathBuf {
        let stem = dbc.to_string_lossy();
        std::path::PathBuf::from(format!("{}.map.toml", stem.strip_suffix(".dbc").unwrap_or(&stem)))
    }

    /// Reads `dbc` with the mapping `map` (default: [`DbcNetwork::default_map`]).
    pub fn load(dbc: &Path, map: Option<&Path>) -> Result<DbcNetwork, SimError> {
        let default_map;
        let map = match map {
            Some(m) => m,
            None => {
                default_map = DbcNetwork::default_map(dbc);
                &default_map
            }
        };
        let (dbc_parsed, map_parsed) = load(dbc, map)?;
        Ok(DbcNetwork {
            dbc: dbc_parsed,
            map: map_parsed,
            source: format!("{} with {}", dbc.display(), map.display()),
        })
    }

    /// Reads `dbc` alone: its message set, analysed without a mapping (no observation, no
    /// controller; see [`DbcMap::message_set_only`]).
    pub fn load_message_set(dbc: &Path) -> Result<DbcNetwork, SimError> {
        Ok(DbcNetwork {
            dbc: load_dbc(dbc)?,
            map: DbcMap::message_set_only(),
            source: format!("{} (its message set, no mapping file)", dbc.display()),
        })
    }

    /// The shipped HalfCheetah example network (`firmware-sim/networks/half-cheetah.dbc`).
    pub fn example_half_cheetah() -> Result<DbcNetwork, SimError> {
        let (dbc, map) = parse(
            EXAMPLE_HALF_CHEETAH_DBC,
            "half-cheetah.dbc",
            EXAMPLE_HALF_CHEETAH_MAP,
            "half-cheetah.map.toml",
        )?;
        Ok(DbcNetwork {
            dbc,
            map,
            source: "the built-in example network half-cheetah.dbc with half-cheetah.map.toml"
                .into(),
        })
    }

    /// The bus configuration for observations of `obs_len` components every `period` seconds.
    pub fn bus_config(&self, obs_len: usize, period: f64) -> Result<BusConfig, SimError> {
        bus_config(&self.dbc, &self.map, obs_len, period, &self.source)
    }
}

fn bad(what: &str, m: String) -> SimError {
    SimError::BadNetwork(format!("{what}: {m}"))
}

fn num(v: &NumericValue) -> f64 {
    match *v {
        NumericValue::Uint(u) => u as f64,
        NumericValue::Int(i) => i as f64,
        NumericValue::Double(d) => d,
    }
}

/// A message's identifier.
pub fn can_id(id: MessageId) -> CanId {
    match id {
        MessageId::Standard(v) => CanId::new(v as u32, false),
        MessageId::Extended(v) => CanId::new(v, true),
    }
}

/// Reads the DBC and mapping files.
pub fn load(dbc: &Path, map: &Path) -> Result<(Dbc, DbcMap), SimError> {
    let text = read_text(dbc)?;
    let map_text = read_text(map)?;
    parse(&text, &dbc.display().to_string(), &map_text, &map.display().to_string())
}

/// Largest DBC or mapping file read (vehicle-wide DBCs reach a few MB).
pub const MAX_FILE_BYTES: u64 = 16 << 20;
/// Most messages a DBC network may have: a bus of 11-bit IDs has 2,048; more is several
/// networks in one file (and each message costs the analysis a few milliseconds).
pub const MAX_MESSAGES: usize = 2048;

fn read_text(p: &Path) -> Result<String, SimError> {
    use std::io::Read;
    let io = |e| SimError::Io(p.to_path_buf(), e);
    let file = crate::inputs::open(p)?;
    let mut bytes = Vec::new();
    // A device such as /dev/zero has no length: read one byte past the limit to tell.
    file.take(MAX_FILE_BYTES + 1).read_to_end(&mut bytes).map_err(io)?;
    if bytes.len() as u64 > MAX_FILE_BYTES {
        return Err(bad(
            &p.display().to_string(),
            format!(
                "larger than {} MiB: not a DBC or mapping file of one network",
                MAX_FILE_BYTES >> 20
            ),
        ));
    }
    // DBC files are often cp1252; comments may hold non-UTF-8 bytes that nothing here uses.
    Ok(String::from_utf8(bytes).unwrap_or_else(|e| {
        e.into_bytes().iter().map(|&b| if b.is_ascii() { b as char } else { '?' }).collect()
    }))
}

/// Parses DBC and mapping text (`dbc_name`, `map_name` name them in errors).
pub fn parse(
    dbc_text: &str,
    dbc_name: &str,
    map_text: &str,
    map_name: &str,
) -> Result<(Dbc, DbcMap), SimError> {
    let dbc = parse_dbc(dbc_text, dbc_name)?;
    let map: DbcMap =
        toml::from_str(map_text).map_err(|e| bad(map_name, e.message().replace('\n', ": ")))?;
    // `[bus]` holds the bus settings; its nodes (the defaults unless the file lists some)
    // and messages come from the DBC.
    if map.bus.nodes != super::default_sensor_nodes(3, false) || !map.bus.messages.is_empty() {
        return Err(bad(
            map_name,
            "[bus] may not list nodes or messages: they come from the DBC".into(),
        ));
    }
    Ok((dbc, map))
}

/// Reads a DBC file alone, for its message set without a mapping
/// ([`DbcMap::message_set_only`]).
pub fn load_dbc(dbc: &Path) -> Result<Dbc, SimError> {
    parse_dbc(&read_text(dbc)?, &dbc.display().to_string())
}

/// Parses DBC text (`dbc_name` names it in errors).
pub fn parse_dbc(dbc_text: &str, dbc_name: &str) -> Result<Dbc, SimError> {
    // UTF-16 (what some Windows tools save) puts a NUL byte beside every ASCII letter.
    if let Some(at) = dbc_text.find('\0') {
        return Err(bad(
            dbc_name,
            format!(
                "not a DBC file: a NUL byte at offset {at} (UTF-16? save the DBC as UTF-8 or cp1252)"
            ),
        ));
    }
    // A UTF-8 byte-order mark is an editor's, not part of the DBC grammar.
    let dbc_text = dbc_text.strip_prefix('\u{feff}').unwrap_or(dbc_text);
    // The parser folds an identifier beyond 32 bits' extended flag + 29 bits into range
    // (`BO_ 4294967295` became 0x1FFFFFFF): refuse it from the text.
    for (i, line) in dbc_text.lines().enumerate() {
        // `BO_` and the ID may be separated by any blanks (a tab as well as spaces); the
        // parser read `BO_<tab>4294967295` as another ID than the text says.
        let Some(rest) = line.trim_start().strip_prefix("BO_") else { continue };
        if !rest.starts_with([' ', '\t']) {
            continue; // BO_TX_BU_ and other keywords that begin with BO_
        }
        let id = rest.split_whitespace().next().unwrap_or("");
        // 0xC0000000 is Vector's pseudo-message of unassigned signals
        // (VECTOR__INDEPENDENT_SIG_MSG), not a frame.
        if let Ok(v) = id.parse::<u64>()
            && v != 0xC000_0000
        {
            let extended = v & 0x8000_0000 != 0;
            let raw = v & !0x8000_0000;
            if v > u32::MAX as u64 || (extended && raw > 0x1FFF_FFFF) || (!extended && raw > 0x7FF)
            {
                return Err(bad(
                    dbc_name,
                    format!(
                        "line {}: BO_ {id} is not a CAN ID (11 bits, or 29 bits with the extended flag 0x80000000)",
                        i + 1
                    ),
                ));
            }
        }
    }
    let dbc = Dbc::try_from(dbc_text)
        .map_err(|e| bad(dbc_name, format!("not a DBC file: {}", parser_reason(&e.to_string()))))?;
    check_references(&dbc).map_err(|why| bad(dbc_name, why))?;
    Ok(dbc)
}

/// A message's ID as the DBC writes it (`BO_ 304`, the extended flag included).
fn id_text(id: &MessageId) -> String {
    match *id {
        MessageId::Standard(v) => v.to_string(),
        MessageId::Extended(v) => (u64::from(v) | 0x8000_0000).to_string(),
    }
}

/// What the parser accepts but a network cannot mean: a signal whose range has its minimum
/// above its maximum; a `BA_`, `VAL_` or `SIG_VALTYPE_` line naming a message or signal the
/// file does not define; one message attribute given twice for one message; a numeric message
/// attribute outside the range its `BA_DEF_` gives (a range of `0 0` is unbounded, as Vector's
/// tools read it).
fn check_references(dbc: &Dbc) -> Result<(), String> {
    let message = |id: &MessageId| dbc.messages.iter().find(|m| m.id == *id);
    let signal = |id: &MessageId, name: &str, line: &str| -> Result<(), String> {
        let m = message(id)
            .ok_or_else(|| format!("{line} names message {}, which no BO_ defines", id_text(id)))?;
        // (Two messages with one ID are refused later, by name: here any of them counts.)
        let with_id = dbc.messages.iter().filter(|m| m.id == *id);
        if with_id.flat_map(|m| &m.signals).any(|s| s.name == name) {
            Ok(())
        } else {
            Err(format!(
                "{line} names signal {name} of message {}, which has none of that name",
                m.name
            ))
        }
    };
    for m in &dbc.messages {
        for s in &m.signals {
            if num(&s.min) > num(&s.max) {
                return Err(format!(
                    "signal {}.{}: its range [{}|{}] has the minimum above the maximum",
                    m.name,
                    s.name,
                    num(&s.min),
                    num(&s.max)
                ));
            }
        }
    }
    for a in &dbc.attribute_values_message {
        let Some(m) = message(&a.message_id) else {
            return Err(format!(
                "BA_ \"{}\" names message {}, which no BO_ defines",
                a.name,
                id_text(&a.message_id)
            ));
        };
        let given = dbc
            .attribute_values_message
            .iter()
            .filter(|b| b.name == a.name && b.message_id == a.message_id)
            .count();
        if given > 1 {
            return Err(format!("message {}: BA_ \"{}\" is given {given} times", m.name, a.name));
        }
        use can_dbc::{AttributeDefinition as Def, AttributeValueType as Type};
        let range = dbc.attribute_definitions.iter().find_map(|d| match d {
            Def::Message(name, Type::Int(lo, hi) | Type::Hex(lo, hi) | Type::Float(lo, hi))
                if *name == a.name =>
            {
                Some((num(lo), num(hi)))
            }
            _ => None,
        });
        let value = match &a.value {
            AttributeValue::Uint(v) => Some(*v as f64),
            AttributeValue::Int(v) => Some(*v as f64),
            AttributeValue::Double(v) => Some(*v),
            AttributeValue::String(_) => None,
        };
        if let (Some((lo, hi)), Some(v)) = (range, value)
            && (lo, hi) != (0.0, 0.0)
            && !(lo..=hi).contains(&v)
        {
            return Err(format!(
                "message {}: BA_ \"{}\" {} is outside its BA_DEF_ range {lo}..{hi}",
                m.name,
                a.name,
                attribute_text(&a.value)
            ));
        }
    }
    for a in &dbc.attribute_values_signal {
        signal(&a.message_id, &a.signal_name, &format!("BA_ \"{}\"", a.name))?;
    }
    for v in &dbc.value_descriptions {
        if let can_dbc::ValueDescription::Signal { message_id, name, .. } = v {
            signal(message_id, name, "VAL_")?;
        }
    }
    for v in &dbc.signal_extended_value_type_list {
        signal(&v.message_id, &v.signal_name, "SIG_VALTYPE_")?;
    }
    Ok(())
}

/// The DBC parser's diagnostic as one printable line: where (its `--> LINE:COLUMN`) and why
/// (its `= expected ...` note), without the quoted input between them, which may hold
/// anything the file holds.
fn parser_reason(text: &str) -> String {
    let location = text.lines().find_map(|l| l.trim().strip_prefix("--> ")).map(|loc| {
        match loc.trim().split_once(':') {
            Some((line, column)) => format!("line {line}, column {column}"),
            None => loc.trim().to_string(),
        }
    });
    let note = text.lines().rev().find_map(|l| l.trim().strip_prefix("= "));
    let first = text.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("");
    let reason = match (location, note) {
        (Some(at), Some(why)) => format!("{at}: {why}"),
        (Some(at), None) => at,
        (None, Some(why)) => why.to_string(),
        (None, None) => first.to_string(),
    };
    reason.chars().map(|c| if c.is_control() { '?' } else { c }).take(200).collect()
}

/// An attribute's value as the DBC writes it (`-10`, `2.5`, `"fast"`), not Rust's `Int(-10)`.
fn attribute_text(v: &AttributeValue) -> String {
    match v {
        AttributeValue::Uint(v) => v.to_string(),
        AttributeValue::Int(v) => v.to_string(),
        AttributeValue::Double(v) => v.to_string(),
        AttributeValue::String(s) => format!("{s:?}"),
    }
}

/// Longest cycle time a message may have, ms (an hour).
pub const MAX_CYCLE_MS: f64 = 3_600_000.0;
/// Most transmit mailboxes a node may have.
pub const MAX_MAILBOXES: usize = 32;
/// Longest deadline, microseconds (an hour).
pub const MAX_DEADLINE_US: f64 = 3.6e9;

/// Most bytes a CAN FD frame carries.
const MAX_FRAME_BYTES: u64 = 64;
/// Longest signal, bits (the DBC's signals are at most 64-bit integers or doubles).
const MAX_SIGNAL_BITS: u64 = 64;

/// Vector's pseudo-message holding signals not sent in any frame (`BO_ 3221225472
/// VECTOR__INDEPENDENT_SIG_MSG: 0 Vector__XXX`): 0 bytes with signals, by design.
fn is_independent_signals(m: &Message) -> bool {
    m.name == "VECTOR__INDEPENDENT_SIG_MSG"
}

/// Why a signal's bits do not lie in its message's payload, if they do not: its length is 1 to
/// 64 bits, its start bit and every bit it occupies inside the message's `size` bytes. Checked
/// on the DBC's own 64-bit numbers, before anything narrows them.
fn signal_outside_payload(m: &Message, s: &can_dbc::Signal) -> Option<String> {
    let payload_bits = m.size.min(MAX_FRAME_BYTES) * 8;
    if !(1..=MAX_SIGNAL_BITS).contains(&s.size) {
        return Some(format!("{} bits long (a signal has 1 to {MAX_SIGNAL_BITS})", s.size));
    }
    if s.start_bit >= payload_bits {
        return Some(format!(
            "start bit {} is past the message's {} bytes (bits 0 to {})",
            s.start_bit,
            m.size,
            payload_bits.saturating_sub(1)
        ));
    }
    signal_bits(s).into_iter().find(|&b| u64::from(b) >= payload_bits).map(|b| {
        format!(
            "bits {}|{}@{} reach bit {b}, past the message's {} bytes",
            s.start_bit,
            s.size,
            if s.byte_order == ByteOrder::LittleEndian { 1 } else { 0 },
            m.size
        )
    })
}

/// Whether two signals of one message can be in one frame together: always, unless both are
/// multiplexed and their multiplexor values differ. With extended multiplexing (a signal that
/// is both multiplexed and a multiplexor) which multiplexor a value belongs to is in
/// `SG_MUL_VAL_`, so there only the signals in every frame are checked against the others.
fn sent_together(a: &can_dbc::Signal, b: &can_dbc::Signal, extended_mux: bool) -> bool {
    use MultiplexIndicator::{MultiplexedSignal, MultiplexorAndMultiplexedSignal};
    let value = |s: &can_dbc::Signal| match s.multiplexer_indicator {
        MultiplexedSignal(v) | MultiplexorAndMultiplexedSignal(v) => Some(v),
        _ => None,
    };
    match (value(a), value(b)) {
        (Some(x), Some(y)) => !extended_mux && x == y,
        _ => true,
    }
}

/// The payload bits a signal occupies (Intel: upwards from the start bit; Motorola: the DBC
/// start bit is the most significant bit, counting down within a byte and on into the next
/// byte's top bit). Only for a signal [`signal_outside_payload`] has no objection to beyond
/// the payload's end (its start and length then fit in 32 bits).
fn signal_bits(s: &can_dbc::Signal) -> Vec<u32> {
    let start = u32::try_from(s.start_bit).unwrap_or(u32::MAX);
    let size = u32::try_from(s.size.min(MAX_SIGNAL_BITS)).unwrap_or(0);
    if s.byte_order == ByteOrder::LittleEndian {
        (start..start.saturating_add(size)).collect()
    } else {
        let mut bits = Vec::with_capacity(size as usize);
        let mut pos = start;
        for _ in 0..size {
            bits.push(pos);
            pos = if pos % 8 == 0 { pos.saturating_add(15) } else { pos - 1 };
        }
        bits
    }
}

/// The DBC's meaning checked against what the simulation needs, each problem one line
/// naming the message, signal or mapping field: signals of one message with one name or
/// overlapping bits, a zero or non-finite factor, cycle times that are not positive whole
/// milliseconds, senders the DBC does not declare, a controller that also sends sensor data,
/// a counter the sensor messages do not have, and mapping numbers outside their ranges.
fn check_network(dbc: &Dbc, map: &DbcMap, period: f64, what: &str) -> Result<(), SimError> {
    if dbc.messages.len() > MAX_MESSAGES {
        return Err(bad(
            what,
            format!(
                "{} messages; one network has at most {MAX_MESSAGES} (split the DBC per bus)",
                dbc.messages.len()
            ),
        ));
    }
    let declared = |n: &str| dbc.nodes.iter().any(|d| d.0 == n);
    let sensor_messages: Vec<&str> =
        map.observation.iter().filter_map(|p| p.split_once('.').map(|(m, _)| m)).collect();
    let mut message_names: std::collections::BTreeSet<&str> = std::collections::BTreeSet::new();
    // Every frame's identifier, event-driven messages' too (the bus configuration checks
    // only the messages it simulates).
    let mut ids: BTreeMap<(u32, bool), &str> = BTreeMap::new();
    for m in &dbc.messages {
        if !message_names.insert(m.name.as_str()) {
            return Err(bad(
                what,
                format!("two messages are named {} (the mapping names messages)", m.name),
            ));
        }
        let id = can_id(m.id);
        if !is_independent_signals(m)
            && let Some(other) = ids.insert((id.id, id.extended), m.name.as_str())
        {
            return Err(bad(
                what,
                format!(
                    "messages {other} and {} have one ID, {} (a CAN ID names one message)",
                    m.name,
                    id.label()
                ),
            ));
        }
        if m.size > MAX_FRAME_BYTES {
            return Err(bad(
                what,
                format!(
                    "message {} has {} bytes; a CAN FD frame carries at most {MAX_FRAME_BYTES}",
                    m.name, m.size
                ),
            ));
        }
        if !is_independent_signals(m) {
            if let (0, Some(s)) = (m.size, m.signals.first()) {
                return Err(bad(
                    what,
                    format!("message {} has 0 bytes but declares signal {}", m.name, s.name),
                ));
            }
            for s in &m.signals {
                if let Some(why) = signal_outside_payload(m, s) {
                    return Err(bad(what, format!("signal {}.{}: {why}", m.name, s.name)));
                }
                // The codec's reading of SIG_VALTYPE_ (one mapping for both).
                let float_bits = match codec(dbc, m, s).kind {
                    ValueKind::Float32 => Some(32),
                    ValueKind::Float64 => Some(64),
                    _ => None,
                };
                if let Some(bits) = float_bits.filter(|&bits| s.size != bits) {
                    return Err(bad(
                        what,
                        format!(
                            "signal {}.{}: SIG_VALTYPE_ makes it a {bits}-bit float, but it is {} bits long",
                            m.name, s.name, s.size
                        ),
                    ));
                }
            }
        }
        let mut names: Vec<&str> = Vec::new();
        for s in &m.signals {
            if names.contains(&s.name.as_str()) {
                return Err(bad(
                    what,
                    format!("message {} has two signals named {}", m.name, s.name),
                ));
            }
            names.push(&s.name);
            if s.factor == 0.0 || !s.factor.is_finite() || !s.offset.is_finite() {
                return Err(bad(
                    what,
                    format!(
                        "signal {}.{}: factor {} and offset {} (the factor must be finite and not 0)",
                        m.name, s.name, s.factor, s.offset
                    ),
                ));
            }
        }
        // Signals sent in one frame must not share bits: the plain signals and the multiplexor
        // with each other and with every multiplexed signal, and the multiplexed signals of one
        // multiplexor value with each other. (The independent-signals pseudo-message is not a
        // frame.)
        let extended_mux = m.signals.iter().any(|s| {
            matches!(
                s.multiplexer_indicator,
                MultiplexIndicator::MultiplexorAndMultiplexedSignal(_)
            )
        });
        let bits: Vec<Vec<u32>> = m.signals.iter().map(signal_bits).collect();
        let signals = if is_independent_signals(m) { &[][..] } else { &m.signals[..] };
        for (i, a) in signals.iter().enumerate() {
            for (j, b) in signals.iter().enumerate().skip(i + 1) {
                if !sent_together(a, b, extended_mux) {
                    continue;
                }
                if let Some(bit) = bits[i].iter().find(|bit| bits[j].contains(bit)) {
                    return Err(bad(
                        what,
                        format!(
                            "message {}: signals {} and {} overlap (both use bit {bit})",
                            m.name, a.name, b.name
                        ),
                    ));
                }
            }
        }
        if let Some(v) = dbc.resolved_message_attribute(m.id, "GenMsgCycleTime") {
            let ms = match v {
                AttributeValue::Uint(v) => Some(*v as f64),
                AttributeValue::Int(v) => Some(*v as f64),
                AttributeValue::Double(v) => Some(*v),
                AttributeValue::String(_) => None,
            };
            let ok = ms.is_some_and(|ms| ms.fract() == 0.0 && (0.0..=MAX_CYCLE_MS).contains(&ms));
            if !ok {
                return Err(bad(
                    what,
                    format!(
                        "message {}: GenMsgCycleTime {} is not a whole number of milliseconds from 0 (event-driven) to {MAX_CYCLE_MS}",
                        m.name,
                        attribute_text(v)
                    ),
                ));
            }
        }
        let sensor = sensor_messages.contains(&m.name.as_str());
        match m.transmitter.as_deref() {
            None | Some("Vector__XXX") if sensor => {
                return Err(bad(
                    what,
                    format!("sensor message {} has no sender (Vector__XXX): name its ECU", m.name),
                ));
            }
            Some(t) if t != "Vector__XXX" && !declared(t) => {
                return Err(bad(
                    what,
                    format!("message {}: sender {t} is not declared in BU_", m.name),
                ));
            }
            _ => {}
        }
        if sensor && map.controller.iter().any(|c| Some(c.as_str()) == m.transmitter.as_deref()) {
            return Err(bad(
                what,
                format!(
                    "sensor message {} is sent by the controller node {}: sensor data comes from sensor nodes",
                    m.name,
                    m.transmitter.as_deref().unwrap_or("")
                ),
            ));
        }
    }
    if map.controller.is_empty() && !map.message_set_only {
        return Err(bad(
            what,
            "the mapping names no controller node (controller = [\"Node\"])".into(),
        ));
    }
    if let Some(c) = &map.counter {
        // The counter says when a frame was sampled; it is no part of the plant's state.
        if let Some((i, path)) = map
            .observation
            .iter()
            .enumerate()
            .find(|(_, p)| p.split_once('.').is_some_and(|(_, signal)| signal == c))
        {
            return Err(bad(
                what,
                format!(
                    "observation[{i}] = {path} is the rolling counter (counter = {c:?}), not an observation"
                ),
            ));
        }
        let found = dbc
            .messages
            .iter()
            .filter(|m| sensor_messages.contains(&m.name.as_str()))
            .any(|m| m.signals.iter().any(|s| &s.name == c));
        if !found {
            return Err(bad(
                what,
                format!("counter = {c:?}: no sensor message has a signal of that name"),
            ));
        }
    }
    for (m, d) in &map.deadline_us {
        if !(d.is_finite() && *d > 0.0 && *d <= MAX_DEADLINE_US) {
            return Err(bad(
                what,
                format!("[deadline_us] {m} = {d}: a deadline is 0 < us <= {MAX_DEADLINE_US}"),
            ));
        }
    }
    let period_us = period * 1e6;
    for (n, p) in &map.phase_us {
        if !(p.is_finite() && *p >= 0.0 && *p < period_us) {
            return Err(bad(
                what,
                format!(
                    "[phase_us] {n} = {p}: a sampling phase is 0 <= us < the control period ({period_us} us)"
                ),
            ));
        }
    }
    for (n, k) in &map.mailboxes {
        if !(1..=MAX_MAILBOXES).contains(k) {
            return Err(bad(
                what,
                format!("[mailboxes] {n} = {k}: a node has 1 to {MAX_MAILBOXES}"),
            ));
        }
    }
    Ok(())
}

/// The message's cycle time in milliseconds, if it has one (0 counts as none).
pub fn cycle_ms(dbc: &Dbc, m: &Message) -> Option<f64> {
    match dbc.resolved_message_attribute(m.id, "GenMsgCycleTime")? {
        AttributeValue::Uint(v) => Some(*v as f64),
        AttributeValue::Int(v) => Some(*v as f64),
        AttributeValue::Double(v) => Some(*v),
        AttributeValue::String(_) => None,
    }
    .filter(|v| *v > 0.0)
}

/// A DBC signal's codec.
pub fn codec(dbc: &Dbc, m: &Message, signal: &can_dbc::Signal) -> SignalCodec {
    let kind = match dbc.extended_value_type_for_signal(m.id, &signal.name) {
        Some(SignalExtendedValueType::IEEEfloat32Bit) => ValueKind::Float32,
        Some(SignalExtendedValueType::IEEEdouble64bit) => ValueKind::Float64,
        _ => match signal.value_type {
            ValueType::Signed => ValueKind::Signed,
            ValueType::Unsigned => ValueKind::Unsigned,
        },
    };
    SignalCodec {
        name: signal.name.clone(),
        start_bit: signal.start_bit as u32,
        size: signal.size as u32,
        little_endian: signal.byte_order == ByteOrder::LittleEndian,
        kind,
        factor: signal.factor,
        offset: signal.offset,
        min: num(&signal.min),
        max: num(&signal.max),
    }
}

/// The node that sends a message (the message's name when the DBC names none).
pub fn sender(m: &Message) -> String {
    m.transmitter.clone().filter(|t| t != "Vector__XXX").unwrap_or_else(|| m.name.clone())
}

/// The bus configuration for `dbc` under `map` with observations of `obs_len` components and
/// a control period of `period` seconds. `source` names the files (for the report).
pub fn bus_config(
    dbc: &Dbc,
    map: &DbcMap,
    obs_len: usize,
    period: f64,
    source: &str,
) -> Result<BusConfig, SimError> {
    let what = source;
    check_network(dbc, map, period, what)?;
    if map.observation.len() != obs_len {
        return Err(bad(
            what,
            format!(
                "the mapping names {} observation signals, the task's observation has {obs_len}",
                map.observation.len()
            ),
        ));
    }
    // Sensor messages: the messages the observation's signals are in, with their slots.
    let mut slots: BTreeMap<String, Vec<Slot>> = BTreeMap::new();
    for (i, path) in map.observation.iter().enumerate() {
        let (mname, sname) = path.split_once('.').ok_or_else(|| {
            bad(what, format!("observation[{i}] = `{path}`: write it as \"Message.Signal\""))
        })?;
        let m = dbc.messages.iter().find(|m| m.name == mname).ok_or_else(|| {
            bad(what, format!("observation[{i}]: the DBC has no message `{mname}`"))
        })?;
        let s = m.signals.iter().find(|s| s.name == sname).ok_or_else(|| {
            bad(what, format!("observation[{i}]: message {mname} has no signal `{sname}`"))
        })?;
        if s.multiplexer_indicator != MultiplexIndicator::Plain {
            return Err(bad(
                what,
                format!("observation[{i}] = {path} is multiplexed, which is not supported"),
            ));
        }
        if map.observation[..i].contains(path) {
            return Err(bad(what, format!("observation[{i}] = {path} is listed twice")));
        }
        slots.entry(mname.to_string()).or_default().push(Slot { obs: i, codec: codec(dbc, m, s) });
    }
    let mut cfg = BusConfig {
        nodes: Vec::new(),
        messages: Vec::new(),
        skipped: Vec::new(),
        source: Some(source.to_string()),
        ..map.bus.clone()
    };
    let max_bytes = if cfg.fd { 64 } else { 8 };
    let mut sensor_nodes: Vec<NodeConfig> = Vec::new();
    for m in &dbc.messages {
        let id = can_id(m.id);
        let from = sender(m);
        let cycle = cycle_ms(dbc, m);
        if m.size as usize > max_bytes {
            return Err(bad(
                what,
                format!(
                    "message {} has {} bytes; {}",
                    m.name,
                    m.size,
                    if cfg.fd {
                        "CAN FD carries at most 64"
                    } else {
                        "set fd = true in [bus] for CAN FD"
                    }
                ),
            ));
        }
        if let Some(s) = slots.remove(&m.name) {
            let ticks = match cycle {
                None => 1,
                Some(ms) => {
                    let t = ms * 1e-3 / period;
                    if (t - t.round()).abs() > 1e-6 || t.round() < 1.0 {
                        return Err(bad(
                            what,
                            format!(
                                "sensor message {}: GenMsgCycleTime {ms} ms is not a whole number of control periods ({} ms)",
                                m.name,
                                period * 1e3
                            ),
                        ));
                    }
                    t.round() as u64
                }
            };
            let counter = map
                .counter
                .as_ref()
                .and_then(|c| m.signals.iter().find(|s| &s.name == c).map(|s| codec(dbc, m, s)));
            let spec = SensorFrameSpec {
                name: m.name.clone(),
                id,
                bytes: m.size as usize,
                slots: s,
                counter,
            };
            for c in spec.slots.iter().map(|s| &s.codec).chain(spec.counter.iter()) {
                if !c.fits(spec.bytes) {
                    return Err(bad(
                        what,
                        format!(
                            "signal {}.{} does not fit its {} bytes",
                            m.name, c.name, spec.bytes
                        ),
                    ));
                }
            }
            match sensor_nodes.iter_mut().find(|n| n.name == from) {
                Some(n) => {
                    if n.period_ticks != ticks {
                        return Err(bad(
                            what,
                            format!(
                                "sensor node {from} sends {} every {ticks} ticks but other messages every {} (one sampling period per sensor node)",
                                m.name, n.period_ticks
                            ),
                        ));
                    }
                    n.frames.push(spec);
                }
                None => sensor_nodes.push(NodeConfig {
                    name: from.clone(),
                    id: id.id,
                    signals: 0,
                    phase_us: map.phase_us.get(&from).copied().unwrap_or(0.0),
                    mailboxes: map.mailboxes.get(&from).copied().unwrap_or(3),
                    fifo: false,
                    period_ticks: ticks,
                    extended: Some(id.extended),
                    frames: vec![spec],
                }),
            }
            continue;
        }
        match cycle {
            Some(ms) => cfg.messages.push(MessageConfig {
                name: m.name.clone(),
                id: id.id,
                period_us: ms * 1e3,
                offset_us: 0.0,
                jitter_us: 0.0,
                bytes: m.size as usize,
                payload: Payload::Random,
                deadline_us: map.deadline_us.get(&m.name).copied(),
                extended: Some(id.extended),
                sender: Some(from),
            }),
            None => cfg.skipped.push(SkippedMessage {
                name: m.name.clone(),
                id: id.label(),
                sender: from.clone(),
                reason: if map.controller.contains(&from) {
                    "the controller's, event-driven (no GenMsgCycleTime): not simulated".into()
                } else {
                    "event-driven (no GenMsgCycleTime): not simulated".into()
                },
            }),
        }
    }
    for name in map.deadline_us.keys() {
        if !dbc.messages.iter().any(|m| &m.name == name) {
            return Err(bad(what, format!("[deadline_us] names `{name}`, not a DBC message")));
        }
    }
    for name in map.phase_us.keys().chain(map.mailboxes.keys()) {
        if !sensor_nodes.iter().any(|n| &n.name == name) {
            return Err(bad(
                what,
                format!("`{name}` in [phase_us]/[mailboxes] is not a sensor node"),
            ));
        }
    }
    for c in &map.controller {
        if !dbc.nodes.iter().any(|n| n.0 == *c) && !dbc.messages.iter().any(|m| sender(m) == *c) {
            return Err(bad(what, format!("controller `{c}` is not a node of the DBC")));
        }
    }
    cfg.nodes = sensor_nodes;
    cfg.validate()?;
    Ok(cfg)
}
