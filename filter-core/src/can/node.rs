//! The control tick of a CAN node, without the peripheral: frames received during a tick
//! go through the [`Assembler`] into the delay filter; at the tick's end the actor picks the
//! action from the belief, the actuator frames carry it, and a status frame reports the
//! filter's health. The firmware around it only moves frames between the CAN controller and
//! this loop (an RX interrupt that queues, a timer that calls [`Node::tick`]), so everything
//! here runs, and is tested, on the host.

use super::{ActuatorMessage, Assembler, FrameError as SignalError, SensorMessage};
use crate::{ActionMode, DelayFilter, Dims, FilterConfig, Model, ModelDims, Receipt, Vector};

/// A frame to send: identifier, format and up to 8 payload bytes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Outgoing {
    /// Identifier.
    pub id: u32,
    /// A 29-bit identifier.
    pub extended: bool,
    /// Payload length.
    pub len: u8,
    /// Payload (the first `len` bytes).
    pub data: [u8; 8],
}

/// Why a node cannot be built, or a tick not closed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum NodeError {
    /// The table's observation length is not the model's.
    ObservationLength {
        /// The model's.
        model: u32,
        /// The node's (`OBS`).
        table: usize,
    },
    /// An actuator signal names an action component the model does not have, or a message
    /// is longer than a classic frame.
    Actuator(u16),
    /// The filter refused to close the tick.
    Filter(crate::FrameError),
}

impl core::fmt::Display for NodeError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            NodeError::ObservationLength { model, table } => write!(
                f,
                "the signal table carries {table} observation components, the model takes {model}"
            ),
            NodeError::Actuator(i) => {
                write!(f, "actuator signal {i} is beyond the model's action or a classic frame")
            }
            NodeError::Filter(e) => write!(f, "the filter refused the tick: {e}"),
        }
    }
}

impl core::error::Error for NodeError {}

/// What a received frame did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Arrival {
    /// Not a sensor message, or its observation is still incomplete.
    Pending,
    /// It completed the observation of this emission tick, which the filter took.
    Fused(u64),
    /// It completed an observation the filter refused (too late, a duplicate, ...).
    Refused(u64),
}

/// A node's control loop: the model, the delay filter (window `D`), the assembler (`OBS`
/// components, `PENDING` ticks in assembly) and the actuator table.
pub struct Node<'m, M: ModelDims, const D: usize, const OBS: usize, const PENDING: usize> {
    model: &'m Model<'m, M>,
    filter: DelayFilter<'m, M, D, 1>,
    assembler: Assembler<OBS, PENDING>,
    actuators: &'static [ActuatorMessage],
    status_id: (u32, bool),
    refused: u32,
    undecoded: u32,
}

impl<'m, M: ModelDims, const D: usize, const OBS: usize, const PENDING: usize>
    Node<'m, M, D, OBS, PENDING>
{
    /// A node for `model` with the generated table's `sensors` and `actuators`, sending its
    /// status frame as `status_id` (identifier, extended).
    pub fn new(
        model: &'m Model<'m, M>,
        config: FilterConfig,
        sensors: &'static [SensorMessage],
        actuators: &'static [ActuatorMessage],
        status_id: (u32, bool),
    ) -> Result<Self, NodeError> {
        let dims = Dims::of::<M>();
        if dims.obs as usize != OBS {
            return Err(NodeError::ObservationLength { model: dims.obs, table: OBS });
        }
        for a in actuators {
            if a.bytes > 8 {
                return Err(NodeError::Actuator(a.signals.first().map_or(0, |s| s.0)));
            }
            if let Some((i, _)) = a.signals.iter().find(|(i, _)| u32::from(*i) >= dims.act) {
                return Err(NodeError::Actuator(*i));
            }
        }
        Ok(Node {
            model,
            filter: DelayFilter::new(model, config),
            assembler: Assembler::new(sensors),
            actuators,
            status_id,
            refused: 0,
            undecoded: 0,
        })
    }

    /// The current control tick.
    pub fn now(&self) -> u64 {
        self.filter.now()
    }

    /// The delay filter (its health, counters and belief).
    pub fn filter(&self) -> &DelayFilter<'m, M, D, 1> {
        &self.filter
    }

    /// A frame received during the current tick.
    pub fn receive(&mut self, id: u32, extended: bool, data: &[u8]) -> Arrival {
        match self.assembler.push(id, extended, data, self.filter.now()) {
            Ok(Some((tick, obs))) => match self.filter.receive(tick, &obs) {
                Ok(Receipt::Accepted) => Arrival::Fused(tick),
                Ok(_) | Err(_) => {
                    self.refused = self.refused.saturating_add(1);
                    Arrival::Refused(tick)
                }
            },
            Ok(None) => Arrival::Pending,
            Err(SignalError::Short { .. } | SignalError::Index(_) | SignalError::NotFinite(_)) => {
                self.undecoded = self.undecoded.saturating_add(1);
                Arrival::Pending
            }
        }
    }

    /// Closes the tick: the action (the actor's mean on the belief), its actuator frames and
    /// the status frame into `out` (as many as fit), then the filter advances.
    pub fn tick(&mut self, out: &mut [Outgoing]) -> Result<(M::Act, usize), NodeError> {
        let features = self.filter.features();
        let now = self.filter.now();
        let action = self.model.act(&features, ActionMode::Mean, now);
        let mut n = 0;
        for a in self.actuators {
            let mut data = [0u8; 8];
            a.encode(action.as_slice(), &mut data);
            if let Some(slot) = out.get_mut(n) {
                *slot = Outgoing { id: a.id, extended: a.extended, len: a.bytes, data };
                n += 1;
            }
        }
        let status = self.status();
        if let Some(slot) = out.get_mut(n) {
            *slot =
                Outgoing { id: self.status_id.0, extended: self.status_id.1, len: 8, data: status };
            n += 1;
        }
        self.filter.advance(action.as_slice()).map_err(NodeError::Filter)?;
        Ok((action, n))
    }

    /// The status frame's payload (docs/device.md, "On a vehicle"): byte 0 the staleness
    /// (`t - kappa`, ticks, saturated at 255), byte 1 the catch-up lag, bytes 2-3 the frames
    /// lost so far (little-endian, saturated), byte 4 the frames missing in the window,
    /// byte 5 the observations refused by the filter and byte 6 the frames that did not
    /// decode (each saturated at 255), byte 7 the tick's low 8 bits.
    pub fn status(&self) -> [u8; 8] {
        let h = self.filter.health();
        let sat = |v: u64| v.min(255) as u8;
        let lost = h.lost.min(u32::from(u16::MAX)) as u16;
        let [l0, l1] = lost.to_le_bytes();
        [
            sat(h.staleness),
            sat(h.lag),
            l0,
            l1,
            sat(u64::from(h.missing_in_window)),
            sat(u64::from(self.refused)),
            sat(u64::from(self.undecoded)),
            (self.filter.now() & 0xFF) as u8,
        ]
    }
}
