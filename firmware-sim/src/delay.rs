//! Delay models in control ticks, all bounded by a max delay D, and the delay lines that turn
//! an emitted observation into arrivals at later ticks.
//!
//! Specs: `fixed:N`, `uniform:A:B` (i.i.d. on A..=B), `gauss:MU:SIGMA` (i.i.d., rounded,
//! truncated to [0, D]; MU within [0, D]), and the CAN bus, `can:...`, whose grammar (presets, bus TOML
//! files, DBC networks) is [`crate::can::preset`]'s.

use crate::can::preset::{CanSpec, PresetError};
use crate::can::{BusConfig, CanBus};
use crate::error::SimError;
use crate::rng::SimRng;
use std::collections::BTreeMap;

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

impl DelaySpec {
    /// Parses a spec; `max_delay` is D (fixed and uniform must fit in it).
    pub fn parse(spec: &str, max_delay: u32) -> Result<DelaySpec, SimError> {
        let bad = |why: &str| {
            SimError::BadDelaySpec(format!(
                "`{spec}`: {why}; use fixed:N, uniform:A:B, gauss:MU:SIGMA, can:500k[:load=0.6...], can:bus.toml, can:net.dbc[:map=net.map.toml] or can:example-half-cheetah"
            ))
        };
        let parts: Vec<&str> = spec.split(':').collect();
        let int = |s: &str| crate::can::preset::whole_number(s).map_err(|why| bad(&why));
        let float = |s: &str| crate::can::preset::finite_number(s).map_err(|why| bad(&why));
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
                // The law is truncated to [0, D]: a mean outside it would put nearly every
                // frame at the bound, which is another law than the one asked for (as
                // fixed:N beyond D is refused, not clamped).
                if !(0.0..=max_delay as f64).contains(&mu) {
                    return Err(bad(&format!(
                        "MU = {mu} is outside [0, the max delay D = {max_delay}] (the law is truncated to [0, D])"
                    )));
                }
                Ok(DelaySpec::Gauss(mu, sigma))
            }
            ["can", rest @ ..] if !rest.is_empty() => {
                match crate::can::preset::parse(&rest.join(":")) {
                    Ok(CanSpec::Bus(cfg)) => Ok(DelaySpec::Can(cfg)),
                    Ok(CanSpec::Dbc(net)) => Ok(DelaySpec::CanDbc(net)),
                    Err(PresetError::Spec(why)) => Err(bad(&why)),
                    Err(PresetError::Input(e)) => Err(e),
                }
            }
            _ => Err(bad("unknown delay model")),
        }
    }
}

/// A DBC network and its mapping ([`crate::can::dbc::DbcNetwork`]), as `can:NET.dbc` gives it.
pub use crate::can::dbc::DbcNetwork;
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
pub trait DelayLine: Send + Sync {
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
