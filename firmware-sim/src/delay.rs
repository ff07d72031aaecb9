//! Delay models in control ticks, all bounded by a max delay D, and the delay lines that turn
//! an emitted observation into arrivals at later ticks.
//!
//! Specs: `fixed:N`, `uniform:A:B` (i.i.d. on A..=B), `gauss:MU:SIGMA` (i.i.d., rounded,
//! truncated to [0, D]), and the CAN bus: `can:PATH.toml` or a preset
//! `can:RATE[:opt...]` with RATE `125k`, `250k`, `500k` or `1m` and options `load=F`
//! (background load), `ber=F` (bit error rate), `drop=F` (frame drop probability), `fd`
//! (CAN FD, 64-byte payloads), `data=RATE` (FD data rate), `mb=N` (mailboxes per node),
//! `fifo` (FIFO mailboxes), `offset=F` (when in the period the controller reads), `ext`
//! (29-bit IDs).

use crate::can::{BusConfig, CanBus};
use crate::error::SimError;
use crate::rng::SimRng;
use std::collections::BTreeMap;
use std::path::Path;

/// A parsed delay model.
#[derive(Clone, Debug, PartialEq)]
pub enum DelaySpec {
    /// Every frame exactly N ticks late.
    Fixed(u32),
    /// i.i.d. uniform on A..=B ticks.
    Uniform(u32, u32),
    /// i.i.d. rounded normal, truncated to [0, D].
    Gauss(f64, f64),
    /// The simulated CAN bus.
    Can(Box<BusConfig>),
    /// The simulated CAN bus carrying a DBC network; the bus configuration is built when the
    /// task's observation size and control period are known ([`DbcNetwork::bus_config`]).
    CanDbc(Box<DbcNetwork>),
}

/// A DBC network and its mapping, as given to `can:NET.dbc`.
#[derive(Clone, Debug, PartialEq)]
pub struct DbcNetwork {
    /// The parsed DBC.
    pub dbc: can_dbc::Dbc,
    /// The mapping.
    pub map: crate::can::dbc::DbcMap,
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
        let (dbc_parsed, map_parsed) = crate::can::dbc::load(dbc, map)?;
        Ok(DbcNetwork {
            dbc: dbc_parsed,
            map: map_parsed,
            source: format!("{} with {}", dbc.display(), map.display()),
        })
    }

    /// Reads `dbc` alone: its message set, analysed without a mapping (no observation, no
    /// controller; see [`crate::can::dbc::DbcMap::message_set_only`]).
    pub fn load_message_set(dbc: &Path) -> Result<DbcNetwork, SimError> {
        Ok(DbcNetwork {
            dbc: crate::can::dbc::load_dbc(dbc)?,
            map: crate::can::dbc::DbcMap::message_set_only(),
            source: format!("{} (its message set, no mapping file)", dbc.display()),
        })
    }

    /// The shipped HalfCheetah example network (`firmware-sim/networks/half-cheetah.dbc`).
    pub fn example_half_cheetah() -> Result<DbcNetwork, SimError> {
        let (dbc, map) = crate::can::dbc::parse(
            crate::can::dbc::EXAMPLE_HALF_CHEETAH_DBC,
            "half-cheetah.dbc",
            crate::can::dbc::EXAMPLE_HALF_CHEETAH_MAP,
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
        crate::can::dbc::bus_config(&self.dbc, &self.map, obs_len, period, &self.source)
    }
}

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

impl DelaySpec {
    /// Parses a spec; `max_delay` is D (fixed and uniform must fit in it).
    pub fn parse(spec: &str, max_delay: u32) -> Result<DelaySpec, SimError> {
        let bad = |why: &str| {
            SimError::BadDelaySpec(format!(
                "`{spec}`: {why}; use fixed:N, uniform:A:B, gauss:MU:SIGMA, can:500k[:load=0.6...], can:bus.toml, can:net.dbc[:map=net.map.toml] or can:example-half-cheetah"
            ))
        };
        let parts: Vec<&str> = spec.split(':').collect();
        let int = |s: &str| {
            s.parse::<u32>().map_err(|_| bad(&format!("`{s}` is not a whole number of ticks")))
        };
        let float = |s: &str| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| bad(&format!("`{s}` is not a number")))
        };
        match parts.as_slice() {
            ["fixed", n] => {
                let n = int(n)?;
                if n > max_delay {
                    return Err(bad(&format!("{n} exceeds the max delay D = {max_delay}")));
                }
                Ok(DelaySpec::Fixed(n))
            }
            ["uniform", a, b] => {
                let (a, b) = (int(a)?, int(b)?);
                if a > b || b > max_delay {
                    return Err(bad(&format!("need A <= B <= the max delay D = {max_delay}")));
                }
                Ok(DelaySpec::Uniform(a, b))
            }
            ["gauss", mu, sigma] => {
                let (mu, sigma) = (float(mu)?, float(sigma)?);
                if sigma < 0.0 {
                    return Err(bad("SIGMA must be >= 0"));
                }
                Ok(DelaySpec::Gauss(mu, sigma))
            }
            ["can", rest @ ..] if !rest.is_empty() => {
                let joined = rest.join(":");
                if joined == "example-half-cheetah" {
                    return Ok(DelaySpec::CanDbc(Box::new(DbcNetwork::example_half_cheetah()?)));
                }
                // `NET.dbc` or `NET.DBC` (file names keep their case), optionally `:map=FILE`.
                let lower = joined.to_ascii_lowercase();
                let dbc_map = lower
                    .find(".dbc:map=")
                    .map(|at| (joined[..at + 4].to_string(), Some(joined[at + 9..].to_string())));
                if let Some((dbc, map)) =
                    dbc_map.or_else(|| lower.ends_with(".dbc").then(|| (joined.clone(), None)))
                {
                    if map.as_deref() == Some("") {
                        return Err(bad("`:map=` names no file (can:NET.dbc:map=NET.map.toml)"));
                    }
                    let net = DbcNetwork::load(Path::new(&dbc), map.as_deref().map(Path::new))?;
                    return Ok(DelaySpec::CanDbc(Box::new(net)));
                }
                if joined.ends_with(".toml") {
                    let path = Path::new(&joined);
                    let text = std::fs::read_to_string(path)
                        .map_err(|e| SimError::Io(path.to_path_buf(), e))?;
                    let cfg: BusConfig = toml::from_str(&text).map_err(|e| {
                        SimError::BadInput(format!("{}: {}", path.display(), e.message()))
                    })?;
                    cfg.validate()?;
                    return Ok(DelaySpec::Can(Box::new(cfg)));
                }
                let mut cfg = BusConfig {
                    bitrate: parse_rate(rest[0]).ok_or_else(|| bad("unknown bit rate"))?,
                    ..BusConfig::default()
                };
                let mut seen = std::collections::BTreeSet::new();
                for opt in &rest[1..] {
                    let key = opt.split_once('=').map_or(*opt, |(k, _)| k);
                    if !seen.insert(key) {
                        return Err(bad(&format!("CAN option `{key}` given twice")));
                    }
                    match opt.split_once('=') {
                        Some(("load", v)) => cfg.background_load = float(v)?,
                        Some(("ber", v)) => cfg.bit_error_rate = float(v)?,
                        Some(("drop", v)) => cfg.drop_probability = float(v)?,
                        Some(("data", v)) => {
                            cfg.data_bitrate =
                                parse_rate(v).ok_or_else(|| bad("unknown data rate"))?
                        }
                        Some(("mb", v)) => {
                            let n = int(v)? as usize;
                            cfg.nodes = default_nodes(n, false);
                        }
                        Some(("offset", v)) => cfg.control_offset = float(v)?,
                        Some(("payload", v)) => cfg.payload_bytes = int(v)? as usize,
                        None if *opt == "fd" => {
                            cfg.fd = true;
                            cfg.payload_bytes = 64;
                        }
                        None if *opt == "fifo" => {
                            let mb = cfg.nodes.first().map_or(3, |n| n.mailboxes);
                            cfg.nodes = default_nodes(mb, true);
                        }
                        None if *opt == "ext" => cfg.extended_ids = true,
                        _ => return Err(bad(&format!("unknown CAN option `{opt}`"))),
                    }
                }
                cfg.validate().map_err(|e| bad(&e.to_string()))?;
                Ok(DelaySpec::Can(Box::new(cfg)))
            }
            _ => Err(bad("unknown delay model")),
        }
    }
}

/// The default three sensor nodes with `mailboxes` each ([`crate::can::default_sensor_nodes`]).
pub use crate::can::default_sensor_nodes as default_nodes;

/// An observation that arrived at the controller.
#[derive(Clone, Debug, PartialEq)]
pub struct Arrival {
    /// Emission tick.
    pub tick: u64,
    /// The values as received.
    pub obs: Vec<f32>,
}

/// Turns emitted observations into arrivals.
pub trait DelayLine {
    /// Observation `tick` leaves the sensors.
    fn emit(&mut self, tick: u64, obs: &[f32]);
    /// Everything that has arrived by the controller's read point of `tick`, in arrival order.
    fn arrivals(&mut self, tick: u64) -> Vec<Arrival>;
    /// New episode: forget everything in flight.
    fn reset(&mut self);
    /// Bus counters, if this line is a bus.
    fn bus(&self) -> Option<&CanBus> {
        None
    }
    /// Starts recording the bus's transmissions (a bus only).
    fn enable_log(&mut self) {}
    /// The transmissions recorded so far (a bus only).
    fn take_log(&mut self) -> Vec<crate::can::LoggedFrame> {
        Vec::new()
    }
}

/// An i.i.d. (or fixed) delay line.
pub struct IidLine {
    spec: DelaySpec,
    max_delay: u32,
    rng: SimRng,
    pending: BTreeMap<u64, Vec<Arrival>>,
}

impl IidLine {
    fn sample(&mut self) -> u32 {
        match self.spec {
            DelaySpec::Fixed(n) => n,
            DelaySpec::Uniform(a, b) => a + self.rng.below((b - a + 1) as u64) as u32,
            DelaySpec::Gauss(mu, sigma) => {
                (mu + sigma * self.rng.normal()).round().clamp(0.0, self.max_delay as f64) as u32
            }
            DelaySpec::Can(_) | DelaySpec::CanDbc(_) => 0,
        }
    }
}

impl DelayLine for IidLine {
    fn emit(&mut self, tick: u64, obs: &[f32]) {
        let d = self.sample() as u64;
        self.pending.entry(tick + d).or_default().push(Arrival { tick, obs: obs.to_vec() });
    }

    fn arrivals(&mut self, tick: u64) -> Vec<Arrival> {
        let mut due = Vec::new();
        while let Some((&t, _)) = self.pending.first_key_value() {
            if t > tick {
                break;
            }
            due.extend(self.pending.pop_first().map(|(_, v)| v).unwrap_or_default());
        }
        // Frames due in the same tick arrive in random order.
        for i in (1..due.len()).rev() {
            let j = self.rng.below(i as u64 + 1) as usize;
            due.swap(i, j);
        }
        due
    }

    fn reset(&mut self) {
        self.pending.clear();
    }
}

/// A delay line through the simulated CAN bus.
pub struct CanLine {
    bus: CanBus,
    period: f64,
    offset: f64,
    base: f64,
}

impl DelayLine for CanLine {
    fn emit(&mut self, tick: u64, obs: &[f32]) {
        let t = self.base + tick as f64 * self.period;
        self.bus.emit(tick, t, obs);
    }

    fn arrivals(&mut self, tick: u64) -> Vec<Arrival> {
        let read = self.base + (tick as f64 + self.offset) * self.period;
        self.bus
            .advance_to(read)
            .into_iter()
            .map(|d| Arrival { tick: d.tick, obs: d.obs })
            .collect()
    }

    fn reset(&mut self) {
        self.bus.clear_sensors();
        // Tick 0 of the next episode starts at the next whole period of the bus clock.
        self.base = (self.bus.now() / self.period).ceil() * self.period;
    }

    fn bus(&self) -> Option<&CanBus> {
        Some(&self.bus)
    }

    fn enable_log(&mut self) {
        self.bus.enable_log();
    }

    fn take_log(&mut self) -> Vec<crate::can::LoggedFrame> {
        self.bus.take_log()
    }
}

/// Builds the delay line for `spec`: D = `max_delay` ticks, control period `period`
/// seconds, observations of `obs_len` signals, seeded by `seed`.
pub fn delay_line(
    spec: &DelaySpec,
    max_delay: u32,
    period: f64,
    obs_len: usize,
    seed: u64,
) -> Result<Box<dyn DelayLine>, SimError> {
    Ok(match spec {
        DelaySpec::Can(cfg) => {
            let offset = cfg.control_offset;
            Box::new(CanLine {
                bus: CanBus::new((**cfg).clone(), obs_len, seed)?,
                period,
                offset,
                base: 0.0,
            })
        }
        DelaySpec::CanDbc(net) => {
            let cfg = net.bus_config(obs_len, period)?;
            let offset = cfg.control_offset;
            Box::new(CanLine { bus: CanBus::new(cfg, obs_len, seed)?, period, offset, base: 0.0 })
        }
        other => Box::new(IidLine {
            spec: other.clone(),
            max_delay,
            rng: SimRng::new(seed, 0xDE1A),
            pending: BTreeMap::new(),
        }),
    })
}
