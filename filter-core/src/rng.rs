//! Counter-based random numbers.
//!
//! The filter recomputes past ticks when late frames arrive. A recomputed step must draw the
//! same random numbers as the first time, so nothing here has state: every draw is a hash of
//! `(seed, stream, tick, particle, index)` (SplitMix64's finaliser, applied per field).

/// What a random draw is for; separates the streams so they never share numbers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Stream {
    /// Categorical latent samples (index = group).
    Latent = 1,
    /// Actor exploration noise (index = action dimension).
    Action = 2,
    /// Free for callers (scenarios, weight init).
    User = 3,
}

#[inline]
const fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// 64 random bits for the given key.
#[inline]
pub const fn hash(seed: u64, stream: Stream, tick: u64, particle: u32, index: u32) -> u64 {
    let a = mix(seed ^ mix(stream as u64));
    let b = mix(a ^ tick);
    mix(b ^ (((particle as u64) << 32) | index as u64))
}

/// A uniform `f32` in `[0, 1)` with 24 random bits, for the given key.
#[inline]
pub fn uniform(seed: u64, stream: Stream, tick: u64, particle: u32, index: u32) -> f32 {
    (hash(seed, stream, tick, particle, index) >> 40) as f32 * (1.0 / 16_777_216.0)
}

/// A standard normal `f32` (Box-Muller on two keyed uniforms), for the given key.
pub fn normal(seed: u64, stream: Stream, tick: u64, particle: u32, index: u32) -> f32 {
    let h = hash(seed, stream, tick, particle, index);
    // Two 24-bit uniforms from one hash; u1 in (0, 1] so ln(u1) is finite.
    let u1 = ((h >> 40) as f32 + 1.0) * (1.0 / 16_777_216.0);
    let u2 = ((h >> 8) & 0xFF_FFFF) as f32 * (1.0 / 16_777_216.0);
    libm::sqrtf(-2.0 * libm::logf(u1)) * libm::cosf(2.0 * core::f32::consts::PI * u2)
}
