//! Signals in frame payloads, as a DBC file encodes them, and the sensor frames built from
//! them.
//!
//! A signal occupies `size` bits from `start_bit` in Intel (little-endian: `start_bit` is the
//! least significant bit, counting up) or Motorola (big-endian: `start_bit` is the most
//! significant bit in DBC's numbering, bit 7 of byte 0 is 7, the next bit after bit 0 of a
//! byte is bit 7 of the next byte) order. Integer signals carry `raw = round((value -
//! offset) / factor)`, rounding half to even; values are first clamped to the signal's
//! `[min, max]` (when the DBC gives a range) and the raw value to what `size` bits hold, as
//! an ECU saturates a reading rather than wrapping it. IEEE float signals (`SIG_VALTYPE_`
//! 1 and 2) carry the scaled value's bits. This is cantools' encoding: the test suite checks
//! it bit for bit against cantools on random values.

use super::frame::CanId;

/// How a signal's raw bits are read.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
pub enum ValueKind {
    /// Unsigned integer.
    Unsigned,
    /// Two's-complement integer.
    Signed,
    /// IEEE 754 single (32 bits).
    Float32,
    /// IEEE 754 double (64 bits).
    Float64,
}

/// One signal's place and scaling.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SignalCodec {
    /// Signal name.
    pub name: String,
    /// DBC start bit.
    pub start_bit: u32,
    /// Length in bits (1..=64).
    pub size: u32,
    /// Intel (little-endian) byte order; otherwise Motorola.
    pub little_endian: bool,
    /// Raw value type.
    pub kind: ValueKind,
    /// Physical = raw * factor + offset.
    pub factor: f64,
    /// Offset.
    pub offset: f64,
    /// Smallest physical value (with `max`: no range when both are equal).
    pub min: f64,
    /// Largest physical value.
    pub max: f64,
}

impl SignalCodec {
    /// The payload bit positions (byte * 8 + bit, bit 0 the least significant) of the raw
    /// value's bits, most significant first.
    fn positions(&self) -> impl Iterator<Item = u32> + '_ {
        let mut pos = self.start_bit;
        let first_le = self.start_bit + self.size.saturating_sub(1);
        (0..self.size).map(move |k| {
            if self.little_endian {
                first_le - k
            } else {
                let here = pos;
                // Motorola: walk down within the byte, then on to bit 7 of the next byte.
                pos = if pos.is_multiple_of(8) { pos + 15 } else { pos - 1 };
                here
            }
        })
    }

    /// Whether the signal lies within a payload of `bytes` bytes.
    pub fn fits(&self, bytes: usize) -> bool {
        (1..=64).contains(&self.size)
            && self.positions().all(|p| (p / 8) < bytes as u32)
            && match self.kind {
                ValueKind::Float32 => self.size == 32,
                ValueKind::Float64 => self.size == 64,
                _ => true,
            }
    }

    /// The raw bits for a physical value (clamped as documented in the module).
    pub fn raw(&self, value: f64) -> u64 {
        let v = if self.min < self.max { value.clamp(self.min, self.max) } else { value };
        let scaled = (v - self.offset) / self.factor;
        match self.kind {
            ValueKind::Float32 => (scaled as f32).to_bits() as u64,
            ValueKind::Float64 => scaled.to_bits(),
            ValueKind::Unsigned | ValueKind::Signed => {
                let r = if scaled.is_nan() { 0.0 } else { scaled.round_ties_even() };
                let n = self.size;
                let mask = if n == 64 { u64::MAX } else { (1u64 << n) - 1 };
                if self.kind == ValueKind::Unsigned {
                    let hi = mask as f64;
                    (r.clamp(0.0, hi) as u64) & mask
                } else {
                    let lo = -(2f64.powi(n as i32 - 1));
                    let hi = 2f64.powi(n as i32 - 1) - 1.0;
                    (r.clamp(lo, hi) as i64 as u64) & mask
                }
            }
        }
    }

    /// Writes the signal's raw bits for `value` into `data` (other bits untouched).
    pub fn encode(&self, value: f64, data: &mut [u8]) {
        self.put_raw(self.raw(value), data);
    }

    /// Writes raw bits (e.g. a counter) into `data`.
    pub fn put_raw(&self, raw: u64, data: &mut [u8]) {
        for (k, p) in self.positions().enumerate() {
            let bit = (raw >> (self.size - 1 - k as u32)) & 1 == 1;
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

    /// The raw bits of this signal in `data`.
    pub fn get_raw(&self, data: &[u8]) -> u64 {
        self.positions().fold(0u64, |acc, p| {
            let bit = data.get((p / 8) as usize).is_some_and(|b| b >> (p % 8) & 1 == 1);
            acc << 1 | bit as u64
        })
    }

    /// The physical value in `data`.
    pub fn decode(&self, data: &[u8]) -> f64 {
        let raw = self.get_raw(data);
        let scaled = match self.kind {
            ValueKind::Unsigned => raw as f64,
            ValueKind::Signed => {
                let shift = 64 - self.size;
                ((raw << shift) as i64 >> shift) as f64
            }
            ValueKind::Float32 => f32::from_bits(raw as u32) as f64,
            ValueKind::Float64 => f64::from_bits(raw),
        };
        scaled * self.factor + self.offset
    }

    /// A 32-bit little-endian float at byte `byte` (the native layout of sensor frames without
    /// a DBC file).
    pub fn f32_at(name: String, byte: usize) -> SignalCodec {
        SignalCodec {
            name,
            start_bit: 8 * byte as u32,
            size: 32,
            little_endian: true,
            kind: ValueKind::Float32,
            factor: 1.0,
            offset: 0.0,
            min: 0.0,
            max: 0.0,
        }
    }
}

/// A signal of a sensor frame and the observation component it carries.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Slot {
    /// Observation index.
    pub obs: usize,
    /// Its encoding.
    pub codec: SignalCodec,
}

/// One sensor message: its ID, payload length, the observation signals it carries and an
/// optional rolling counter (the emission tick modulo 2^size, which lets a receiver tell
/// which sample a frame belongs to).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SensorFrameSpec {
    /// Message name.
    pub name: String,
    /// Identifier.
    pub id: CanId,
    /// Payload bytes.
    pub bytes: usize,
    /// Observation signals.
    pub slots: Vec<Slot>,
    /// Rolling sampling counter.
    pub counter: Option<SignalCodec>,
}

impl SensorFrameSpec {
    /// The payload for observation `obs` sampled at `tick`.
    pub fn encode(&self, tick: u64, obs: &[f32]) -> Vec<u8> {
        let mut data = vec![0u8; self.bytes];
        for s in &self.slots {
            s.codec.encode(obs.get(s.obs).copied().unwrap_or(0.0) as f64, &mut data);
        }
        if let Some(c) = &self.counter {
            let mask = if c.size >= 64 { u64::MAX } else { (1u64 << c.size) - 1 };
            c.put_raw(tick & mask, &mut data);
        }
        data
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sig(
        start: u32,
        size: u32,
        le: bool,
        kind: ValueKind,
        factor: f64,
        offset: f64,
    ) -> SignalCodec {
        SignalCodec {
            name: "s".into(),
            start_bit: start,
            size,
            little_endian: le,
            kind,
            factor,
            offset,
            min: 0.0,
            max: 0.0,
        }
    }

    #[test]
    fn intel_and_motorola_layouts() {
        // Intel 12 bits from bit 4: raw 0xABC -> byte0 high nibble C, byte1 AB.
        let mut d = [0u8; 8];
        sig(4, 12, true, ValueKind::Unsigned, 1.0, 0.0).put_raw(0xABC, &mut d);
        assert_eq!(d[..2], [0xC0, 0xAB]);
        // Motorola 12 bits with MSB at bit 7 of byte 0: raw 0xABC -> AB, C0.
        let mut d = [0u8; 8];
        let m = sig(7, 12, false, ValueKind::Unsigned, 1.0, 0.0);
        m.put_raw(0xABC, &mut d);
        assert_eq!(d[..2], [0xAB, 0xC0]);
        assert_eq!(m.get_raw(&d), 0xABC);
        assert!(m.fits(2) && !m.fits(1));
    }

    #[test]
    fn scaling_rounding_clamping_and_sign() {
        let s =
            SignalCodec { min: -10.0, max: 10.0, ..sig(0, 8, true, ValueKind::Signed, 0.1, 0.0) };
        let mut d = [0u8; 1];
        s.encode(-1.25, &mut d); // -12.5 -> -12 (half to even)
        assert_eq!(d[0] as i8, -12);
        assert!((s.decode(&d) + 1.2).abs() < 1e-12);
        s.encode(50.0, &mut d); // clamped to max 10 -> 100
        assert_eq!(d[0], 100);
        let u = sig(0, 4, true, ValueKind::Unsigned, 1.0, 0.0);
        u.encode(99.0, &mut d); // no range: saturates at 15, not wraps
        assert_eq!(d[0] & 0xF, 15);
        let f = sig(0, 32, true, ValueKind::Float32, 1.0, 0.0);
        let mut d = [0u8; 4];
        f.encode(1.5, &mut d);
        assert_eq!(d, 1.5f32.to_le_bytes());
    }
}
