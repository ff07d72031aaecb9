//! CAN frame signals on the device: decoding a DBC signal from a frame's payload into the
//! observation vector, encoding an action into an actuator frame, and unwrapping a rolling
//! sample counter into the emission tick the delay filter takes.
//!
//! A node's signal table is generated on the host from the user's DBC and mapping file
//! (`firmware-sim can-table NET.dbc --map MAP.toml --out signals.rs`) as constants of the
//! types here, so that the device and firmware-sim's decoder read a frame the same way: the
//! tests check them bit for bit against each other on a vehicle network and a candump log.
//!
//! [`Assembler`] gathers a tick's sensor frames into one observation; [`RxQueue`] holds the
//! frames received between ticks; [`Node`] is a node's whole control tick without the
//! peripheral (frames in, the filter, the actor, actuator and status frames out), which
//! `filter-core/can-node` runs on an STM32F405's CAN1.
//!
//! A signal occupies `size` bits from `start_bit` in Intel order (little-endian: `start_bit`
//! is the least significant bit, counting up) or Motorola order (big-endian: `start_bit` is
//! the most significant bit in DBC numbering, where bit 7 of byte 0 is 7 and the bit after
//! bit 0 of a byte is bit 7 of the next). Physical = raw * factor + offset, in `f64` as the
//! DBC's factors are written; encoding clamps to the signal's range (when it has one) and the
//! raw value to what `size` bits hold, rounding half to even (cantools' encoding).
//!
//! ```
//! use filter_core::can::{Signal, SignalKind, unwrap_counter};
//! // A signed 16-bit Motorola signal, 0.0001 rad per bit, MSB at bit 7 of byte 0.
//! const ANGLE: Signal = Signal::new(7, 16, false, SignalKind::Signed, 0.0001, 0.0);
//! let mut data = [0u8; 8];
//! ANGLE.encode(-0.25, &mut data);
//! assert_eq!(data[..2], [0xF6, 0x3C]); // raw -2500
//! assert_eq!(ANGLE.decode(&data), -0.25);
//! // An 8-bit counter reading 250 at tick 1,030: the frame was sampled at tick 1,018.
//! assert_eq!(unwrap_counter(250, 8, 1_030), Some(1_018));
//! ```

mod node;
mod queue;
pub use node::{Arrival, Node, NodeError, Outgoing};
pub use queue::{Received, RxQueue};

/// How a signal's raw bits are read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SignalKind {
    /// Unsigned integer.
    Unsigned,
    /// Two's-complement integer.
    Signed,
    /// IEEE 754 single (32 bits).
    Float32,
    /// IEEE 754 double (64 bits).
    Float64,
}

/// One signal's place and scaling in a payload, as a DBC file states it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Signal {
    /// DBC start bit.
    pub start_bit: u16,
    /// Length in bits (1 to 64).
    pub size: u8,
    /// Intel (little-endian) byte order; otherwise Motorola.
    pub little_endian: bool,
    /// Raw value type.
    pub kind: SignalKind,
    /// Physical = raw * factor + offset.
    pub factor: f64,
    /// Offset.
    pub offset: f64,
    /// Smallest physical value (with `max`: no range when both are equal).
    pub min: f64,
    /// Largest physical value.
    pub max: f64,
}

impl Signal {
    /// A signal without a range.
    pub const fn new(
        start_bit: u16,
        size: u8,
        little_endian: bool,
        kind: SignalKind,
        factor: f64,
        offset: f64,
    ) -> Signal {
        Signal { start_bit, size, little_endian, kind, factor, offset, min: 0.0, max: 0.0 }
    }

    /// The same signal with the range `[min, max]` (encoding clamps to it).
    pub const fn with_range(self, min: f64, max: f64) -> Signal {
        Signal { min, max, ..self }
    }

    /// The payload bit (byte * 8 + bit, bit 0 the least significant) of the raw value's `k`-th
    /// bit, most significant first.
    fn position(&self, k: u32) -> u32 {
        let (start, size) = (u32::from(self.start_bit), u32::from(self.size));
        if self.little_endian {
            (start + size.saturating_sub(1)).saturating_sub(k)
        } else {
            // Motorola: down within a byte, then on to bit 7 of the next byte.
            let (byte, bit) = (start / 8, start % 8);
            let walked = (7 - bit) + k;
            (byte + walked / 8) * 8 + (7 - walked % 8)
        }
    }

    /// Whether the signal lies within a payload of `bytes` bytes (and a float signal has its
    /// width).
    pub fn fits(&self, bytes: usize) -> bool {
        let size = u32::from(self.size);
        (1..=64).contains(&size)
            && (0..size).all(|k| (self.position(k) / 8) < bytes as u32)
            && match self.kind {
                SignalKind::Float32 => size == 32,
                SignalKind::Float64 => size == 64,
                _ => true,
            }
    }

    /// The signal's raw bits in `data` (bits beyond the payload read as 0).
    pub fn get_raw(&self, data: &[u8]) -> u64 {
        (0..u32::from(self.size)).fold(0u64, |acc, k| {
            let p = self.position(k);
            let bit = data.get((p / 8) as usize).is_some_and(|b| (b >> (p % 8)) & 1 == 1);
            (acc << 1) | u64::from(bit)
        })
    }

    /// Writes raw bits into `data` (other bits untouched; bits beyond the payload dropped).
    pub fn put_raw(&self, raw: u64, data: &mut [u8]) {
        let size = u32::from(self.size);
        for k in 0..size {
            let p = self.position(k);
            let bit = (raw >> (size - 1 - k)) & 1 == 1;
            if let Some(b) = data.get_mut((p / 8) as usize) {
                let m = 1u8 << (p % 8);
                if bit {
                    *b |= m;
                } else {
                    *b &= !m;
                }
            }
        }
    }

    /// The raw bits for a physical value: clamped to the range, scaled, rounded half to even
    /// and saturated to `size` bits (a NaN encodes as raw 0).
    pub fn raw(&self, value: f64) -> u64 {
        let v = if self.min < self.max { value.clamp(self.min, self.max) } else { value };
        let scaled = (v - self.offset) / self.factor;
        let n = u32::from(self.size).clamp(1, 64);
        match self.kind {
            SignalKind::Float32 => u64::from((scaled as f32).to_bits()),
            SignalKind::Float64 => scaled.to_bits(),
            SignalKind::Unsigned | SignalKind::Signed => {
                let r = if scaled.is_nan() { 0.0 } else { libm::rint(scaled) };
                let mask = if n == 64 { u64::MAX } else { (1u64 << n) - 1 };
                if self.kind == SignalKind::Unsigned {
                    (r.clamp(0.0, mask as f64) as u64) & mask
                } else {
                    let half = (1u64 << (n - 1)) as f64;
                    (r.clamp(-half, half - 1.0) as i64 as u64) & mask
                }
            }
        }
    }

    /// Writes the raw bits of `value` into `data`.
    pub fn encode(&self, value: f64, data: &mut [u8]) {
        self.put_raw(self.raw(value), data);
    }

    /// The physical value in `data`.
    pub fn decode(&self, data: &[u8]) -> f64 {
        let raw = self.get_raw(data);
        let scaled = match self.kind {
            SignalKind::Unsigned => raw as f64,
            SignalKind::Signed => {
                let shift = 64 - u32::from(self.size).clamp(1, 64);
                ((raw << shift) as i64 >> shift) as f64
            }
            SignalKind::Float32 => f64::from(f32::from_bits(raw as u32)),
            SignalKind::Float64 => f64::from_bits(raw),
        };
        scaled * self.factor + self.offset
    }
}

/// The emission tick a rolling counter of `bits` bits reading `raw` names at tick `now`: the
/// latest tick at or before `now` whose low `bits` bits are `raw` (exact while a frame is less
/// than `2^bits` ticks late). `None` before that tick exists (a counter ahead of a node that
/// has just started) or for a counter wider than 63 bits.
pub fn unwrap_counter(raw: u64, bits: u8, now: u64) -> Option<u64> {
    if bits == 0 || bits > 63 {
        return None;
    }
    let modulus = 1u64 << bits;
    let raw = raw % modulus;
    let t = now - now % modulus + raw;
    if t > now { t.checked_sub(modulus) } else { Some(t) }
}

/// A sensor message of a node's signal table: the observation components it carries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SensorMessage {
    /// Identifier (11 or 29 bits).
    pub id: u32,
    /// A 29-bit identifier.
    pub extended: bool,
    /// Payload bytes.
    pub bytes: u8,
    /// `(observation index, signal)` pairs.
    pub signals: &'static [(u16, Signal)],
    /// The rolling sample counter, if the network has one.
    pub counter: Option<Signal>,
}

/// An actuator message: the action components it carries.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ActuatorMessage {
    /// Identifier.
    pub id: u32,
    /// A 29-bit identifier.
    pub extended: bool,
    /// Payload bytes.
    pub bytes: u8,
    /// `(action index, signal)` pairs.
    pub signals: &'static [(u16, Signal)],
}

/// Why a frame was not decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum FrameError {
    /// The payload is shorter than the message's.
    Short {
        /// Bytes the message has.
        expected: u8,
        /// Bytes the frame carried.
        got: usize,
    },
    /// A signal names an observation or action component beyond the vector given.
    Index(u16),
    /// A decoded value is NaN or infinite (a float signal's bits).
    NotFinite(u16),
}

impl core::fmt::Display for FrameError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            FrameError::Short { expected, got } => {
                write!(f, "the frame has {got} payload bytes, the message {expected}")
            }
            FrameError::Index(i) => write!(f, "component {i} is beyond the vector"),
            FrameError::NotFinite(i) => write!(f, "component {i} decodes to a non-finite value"),
        }
    }
}

impl core::error::Error for FrameError {}

impl SensorMessage {
    /// Decodes the message's observation components from `data` into `obs` (other
    /// components untouched). Refused without writing anything: a short payload, an index
    /// beyond `obs`, a non-finite value.
    pub fn decode_into(&self, data: &[u8], obs: &mut [f32]) -> Result<(), FrameError> {
        if data.len() < usize::from(self.bytes) {
            return Err(FrameError::Short { expected: self.bytes, got: data.len() });
        }
        for (i, s) in self.signals {
            if usize::from(*i) >= obs.len() {
                return Err(FrameError::Index(*i));
            }
            if !(s.decode(data) as f32).is_finite() {
                return Err(FrameError::NotFinite(*i));
            }
        }
        for (i, s) in self.signals {
            if let Some(o) = obs.get_mut(usize::from(*i)) {
                *o = s.decode(data) as f32;
            }
        }
        Ok(())
    }

    /// The emission tick of a frame received at tick `now` (its counter unwrapped), or
    /// `None` without a counter.
    pub fn emission_tick(&self, data: &[u8], now: u64) -> Option<u64> {
        let c = self.counter?;
        unwrap_counter(c.get_raw(data), c.size, now)
    }
}

impl ActuatorMessage {
    /// The payload for `action` (components beyond it encode as 0).
    pub fn encode(&self, action: &[f32], data: &mut [u8]) {
        for (i, s) in self.signals {
            let v = action.get(usize::from(*i)).copied().unwrap_or(0.0);
            s.encode(f64::from(v), data);
        }
    }
}

/// Assembles observations from sensor frames on the device: each frame's emission tick from
/// its rolling counter, its signals into the observation of that tick, and the observation
/// handed out when the last message of its tick has arrived. At most `PENDING` ticks are
/// assembled at once (the oldest is given up for a newer one, counted in
/// [`Assembler::given_up`]); every sensor message is expected every tick (a node that samples
/// less often is not supported here). `OBS` is the observation's length.
#[derive(Clone, Debug)]
pub struct Assembler<const OBS: usize, const PENDING: usize> {
    messages: &'static [SensorMessage],
    ticks: [Option<u64>; PENDING],
    obs: [[f32; OBS]; PENDING],
    got: [u32; PENDING],
    given_up: u32,
}

impl<const OBS: usize, const PENDING: usize> Assembler<OBS, PENDING> {
    /// An assembler for the table's `messages` (at most 32, each with a counter).
    pub const fn new(messages: &'static [SensorMessage]) -> Self {
        const { assert!(PENDING > 0, "an assembler holds at least one tick") };
        Assembler {
            messages,
            ticks: [None; PENDING],
            obs: [[0.0; OBS]; PENDING],
            got: [0; PENDING],
            given_up: 0,
        }
    }

    /// Observations given up unfinished so far (a newer tick needed their place).
    pub fn given_up(&self) -> u32 {
        self.given_up
    }

    /// A frame received at tick `now`. `Ok(Some((emission tick, observation)))` when it
    /// completes its tick's observation; `Ok(None)` when it is not a sensor message of the
    /// table, has no counter, names a tick not yet reached, or leaves its observation
    /// unfinished. A frame that does not decode is refused and changes nothing.
    pub fn push(
        &mut self,
        id: u32,
        extended: bool,
        data: &[u8],
        now: u64,
    ) -> Result<Option<(u64, [f32; OBS])>, FrameError> {
        let Some((k, msg)) =
            self.messages.iter().enumerate().find(|(_, m)| m.id == id && m.extended == extended)
        else {
            return Ok(None);
        };
        if k >= 32 {
            return Ok(None);
        }
        let Some(tick) = msg.emission_tick(data, now) else { return Ok(None) };
        let mut scratch = [0.0f32; OBS];
        msg.decode_into(data, &mut scratch)?;
        let slot = match self.ticks.iter().position(|t| *t == Some(tick)) {
            Some(s) => s,
            None => {
                // A free slot, else the oldest pending tick's.
                let free = self.ticks.iter().position(|t| t.is_none());
                let s = free.unwrap_or_else(|| {
                    (0..PENDING).min_by_key(|&i| self.ticks.get(i).copied().flatten()).unwrap_or(0)
                });
                if free.is_none() {
                    self.given_up += 1;
                }
                if let (Some(t), Some(o), Some(g)) =
                    (self.ticks.get_mut(s), self.obs.get_mut(s), self.got.get_mut(s))
                {
                    *t = Some(tick);
                    *o = [f32::NAN; OBS];
                    *g = 0;
                }
                s
            }
        };
        let (Some(obs), Some(got)) = (self.obs.get_mut(slot), self.got.get_mut(slot)) else {
            return Ok(None);
        };
        for (i, _) in msg.signals {
            if let (Some(o), Some(v)) = (obs.get_mut(usize::from(*i)), scratch.get(usize::from(*i)))
            {
                *o = *v;
            }
        }
        *got |= 1 << k;
        let all =
            if self.messages.len() >= 32 { u32::MAX } else { (1u32 << self.messages.len()) - 1 };
        if *got & all == all {
            let done = *obs;
            if let Some(t) = self.ticks.get_mut(slot) {
                *t = None;
            }
            return Ok(Some((tick, done)));
        }
        Ok(None)
    }
}

#[cfg(test)]
#[allow(clippy::indexing_slicing)]
mod tests {
    use super::*;

    #[test]
    fn motorola_positions_walk_down_then_to_the_next_byte() {
        let m = Signal::new(7, 12, false, SignalKind::Unsigned, 1.0, 0.0);
        let mut d = [0u8; 8];
        m.put_raw(0xABC, &mut d);
        assert_eq!(d[..2], [0xAB, 0xC0]);
        assert_eq!(m.get_raw(&d), 0xABC);
        let i = Signal::new(4, 12, true, SignalKind::Unsigned, 1.0, 0.0);
        let mut d = [0u8; 8];
        i.put_raw(0xABC, &mut d);
        assert_eq!(d[..2], [0xC0, 0xAB]);
        assert!(!Signal::new(63, 16, false, SignalKind::Unsigned, 1.0, 0.0).fits(8));
        assert!(Signal::new(55, 16, false, SignalKind::Unsigned, 1.0, 0.0).fits(8));
    }

    #[test]
    fn counters_unwrap_to_the_latest_tick_and_refuse_what_cannot_be() {
        assert_eq!(unwrap_counter(3, 4, 35), Some(35));
        assert_eq!(unwrap_counter(15, 4, 33), Some(31));
        assert_eq!(unwrap_counter(5, 4, 3), None, "no tick 5 yet, none before it with 5");
        assert_eq!(unwrap_counter(1, 0, 3), None);
        assert_eq!(unwrap_counter(1, 64, 3), None);
    }

    #[test]
    fn frames_that_do_not_fit_are_refused_untouched() {
        static SIGS: [(u16, Signal); 1] =
            [(2, Signal::new(0, 32, true, SignalKind::Float32, 1.0, 0.0))];
        let m = SensorMessage { id: 1, extended: false, bytes: 4, signals: &SIGS, counter: None };
        let mut obs = [7.0f32; 3];
        assert_eq!(
            m.decode_into(&[0, 0], &mut obs),
            Err(FrameError::Short { expected: 4, got: 2 })
        );
        assert_eq!(m.decode_into(&f32::NAN.to_le_bytes(), &mut obs), Err(FrameError::NotFinite(2)));
        assert_eq!(m.decode_into(&[0; 4], &mut obs[..2]), Err(FrameError::Index(2)));
        assert_eq!(obs, [7.0; 3]);
        assert_eq!(m.decode_into(&1.5f32.to_le_bytes(), &mut obs), Ok(()));
        assert_eq!(obs, [7.0, 7.0, 1.5]);
    }
}
