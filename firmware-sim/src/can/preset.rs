//! The CAN part of the delay-spec grammar: what follows `can:` in `--delay can:...` (and
//! `bus --config`). One of
//! - a preset `RATE[:opt...]`: RATE `125k`, `250k`, `500k`, `1m` (or bits per second) and
//!   options `load=F` (background load), `ber=F` (bit error rate), `drop=F` (frame drop
//!   probability), `fd` (CAN FD, 64-byte payloads), `data=RATE` (FD data rate), `mb=N`
//!   (mailboxes per sensor node), `fifo` (FIFO mailboxes), `offset=F` (when in the period the
//!   controller reads), `payload=N` (bytes per frame), `ext` (29-bit IDs), each at most once;
//! - a bus TOML file `PATH.toml` ([`BusConfig`]'s keys);
//! - a DBC network `NET.dbc` with its mapping beside it, or `NET.dbc:map=FILE`;
//! - the built-in example network `example-half-cheetah`.

use super::config::{BusConfig, default_sensor_nodes};
use super::dbc::DbcNetwork;
use crate::error::SimError;
use std::path::Path;

/// What a CAN spec names.
#[derive(Clone, Debug, PartialEq)]
pub enum CanSpec {
    /// A bus configuration (a preset or a bus TOML file).
    Bus(Box<BusConfig>),
    /// A DBC network, whose bus configuration is built once the observation size and the
    /// control period are known ([`DbcNetwork::bus_config`]).
    Dbc(Box<DbcNetwork>),
}

/// Why a CAN spec was refused.
#[derive(Debug)]
#[non_exhaustive]
pub enum PresetError {
    /// The spec's text is wrong (the caller adds the spec and the grammar to the message).
    Spec(String),
    /// A file it names is missing or wrong (the error names the file).
    Input(SimError),
}

impl std::fmt::Display for PresetError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            PresetError::Spec(why) => f.write_str(why),
            PresetError::Input(e) => e.fmt(f),
        }
    }
}

impl std::error::Error for PresetError {}

impl From<SimError> for PresetError {
    fn from(e: SimError) -> Self {
        PresetError::Input(e)
    }
}

/// A field of a spec that counts ticks (or mailboxes, bytes): a whole number, or why not.
pub(crate) fn whole_number(s: &str) -> Result<u32, String> {
    s.parse::<u32>().map_err(|_| format!("`{s}` is not a whole number of ticks"))
}

/// A field of a spec that is a finite number, or why not.
pub(crate) fn finite_number(s: &str) -> Result<f64, String> {
    s.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| format!("`{s}` is not a number"))
}

/// A bit rate: `125k`, `1m`, `500000`.
fn parse_rate(s: &str) -> Option<f64> {
    let s = s.to_ascii_lowercase();
    let (num, mul) = if let Some(n) = s.strip_suffix('k') {
        (n, 1e3)
    } else if let Some(n) = s.strip_suffix('m') {
        (n, 1e6)
    } else {
        (s.as_str(), 1.0)
    };
    num.parse::<f64>().ok().map(|v| v * mul)
}

/// Parses what follows `can:`.
pub fn parse(spec: &str) -> Result<CanSpec, PresetError> {
    let bad = |why: &str| PresetError::Spec(why.to_string());
    if spec == "example-half-cheetah" {
        return Ok(CanSpec::Dbc(Box::new(DbcNetwork::example_half_cheetah()?)));
    }
    // `NET.dbc` or `NET.DBC` (file names keep their case), optionally `:map=FILE`.
    let lower = spec.to_ascii_lowercase();
    let dbc_map = lower
        .find(".dbc:map=")
        .map(|at| (spec[..at + 4].to_string(), Some(spec[at + 9..].to_string())));
    if let Some((dbc, map)) =
        dbc_map.or_else(|| lower.ends_with(".dbc").then(|| (spec.to_string(), None)))
    {
        if map.as_deref() == Some("") {
            return Err(bad("`:map=` names no file (can:NET.dbc:map=NET.map.toml)"));
        }
        let net = DbcNetwork::load(Path::new(&dbc), map.as_deref().map(Path::new))?;
        return Ok(CanSpec::Dbc(Box::new(net)));
    }
    if spec.ends_with(".toml") {
        let path = Path::new(spec);
        let text = crate::inputs::read_to_string(path)?;
        let cfg: BusConfig = toml::from_str(&text)
            .map_err(|e| SimError::BadBusConfig(format!("{}: {}", path.display(), e.message())))?;
        cfg.validate()?;
        return Ok(CanSpec::Bus(Box::new(cfg)));
    }
    let parts: Vec<&str> = spec.split(':').collect();
    let int = |s: &str| whole_number(s).map_err(PresetError::Spec);
    let float = |s: &str| finite_number(s).map_err(PresetError::Spec);
    let mut cfg = BusConfig {
        bitrate: parse_rate(parts[0]).ok_or_else(|| bad("unknown bit rate"))?,
        ..BusConfig::default()
    };
    let mut seen = std::collections::BTreeSet::new();
    for opt in &parts[1..] {
        let key = opt.split_once('=').map_or(*opt, |(k, _)| k);
        if !seen.insert(key) {
            return Err(bad(&format!("CAN option `{key}` given twice")));
        }
        match opt.split_once('=') {
            Some(("load", v)) => cfg.background_load = float(v)?,
            Some(("ber", v)) => cfg.bit_error_rate = float(v)?,
            Some(("drop", v)) => cfg.drop_probability = float(v)?,
            Some(("data", v)) => {
                cfg.data_bitrate = parse_rate(v).ok_or_else(|| bad("unknown data rate"))?
            }
            Some(("mb", v)) => {
                let n = int(v)? as usize;
                cfg.nodes = default_sensor_nodes(n, false);
            }
            Some(("offset", v)) => cfg.control_offset = float(v)?,
            Some(("payload", v)) => cfg.payload_bytes = int(v)? as usize,
            None if *opt == "fd" => {
                cfg.fd = true;
                cfg.payload_bytes = 64;
            }
            None if *opt == "fifo" => {
                let mb = cfg.nodes.first().map_or(3, |n| n.mailboxes);
                cfg.nodes = default_sensor_nodes(mb, true);
            }
            None if *opt == "ext" => cfg.extended_ids = true,
            _ => return Err(bad(&format!("unknown CAN option `{opt}`"))),
        }
    }
    cfg.validate().map_err(|e| bad(&e.to_string()))?;
    Ok(CanSpec::Bus(Box::new(cfg)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bus(spec: &str) -> BusConfig {
        match parse(spec) {
            Ok(CanSpec::Bus(c)) => *c,
            other => panic!("{spec}: {other:?}"),
        }
    }

    fn why(spec: &str) -> String {
        match parse(spec) {
            Err(PresetError::Spec(w)) => w,
            other => panic!("{spec}: {other:?}"),
        }
    }

    #[test]
    fn presets_set_what_they_name() {
        let c = bus("125k:load=0.8:offset=0.25:ber=2e-5");
        assert_eq!(c.bitrate, 125e3);
        assert_eq!((c.background_load, c.control_offset, c.bit_error_rate), (0.8, 0.25, 2e-5));
        let c = bus("500k:fd:data=2m:mb=2:fifo:ext");
        assert!(c.fd && c.extended_ids && c.payload_bytes == 64 && c.data_bitrate == 2e6);
        assert!(c.nodes.iter().all(|n| n.mailboxes == 2 && n.fifo));
        assert_eq!(bus("1m").bitrate, 1e6);
    }

    #[test]
    fn bad_presets_say_why() {
        assert_eq!(why("fast"), "unknown bit rate");
        assert_eq!(why("500k:load=0.1:load=0.2"), "CAN option `load` given twice");
        assert_eq!(why("500k:warp"), "unknown CAN option `warp`");
        assert_eq!(why("500k:load=x"), "`x` is not a number");
        assert_eq!(why("net.dbc:map="), "`:map=` names no file (can:NET.dbc:map=NET.map.toml)");
        assert!(matches!(parse("no-such.toml"), Err(PresetError::Input(_))));
        assert!(matches!(parse("NO-SUCH.DBC"), Err(PresetError::Input(_))));
        assert!(matches!(parse("example-half-cheetah"), Ok(CanSpec::Dbc(_))));
    }
}
