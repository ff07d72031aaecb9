//! CRC-32/ISO-HDLC (the zlib/PNG CRC): reflected polynomial 0xEDB88320, init and final
//! XOR 0xFFFFFFFF. `crc32(b"123456789") == 0xCBF43926`.

const TABLE: [u32; 256] = make_table();

#[allow(clippy::indexing_slicing)] // const fn, compile-time only; i < 256 by the loop
const fn make_table() -> [u32; 256] {
    let mut table = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
            k += 1;
        }
        table[i] = c;
        i += 1;
    }
    table
}

/// A running CRC-32 (for checksums built up piece by piece).
#[derive(Clone, Copy, Debug)]
pub struct Crc32(u32);

impl Default for Crc32 {
    fn default() -> Self {
        Self::new()
    }
}

impl Crc32 {
    /// A fresh CRC.
    pub const fn new() -> Self {
        Crc32(0xFFFF_FFFF)
    }
    /// Feeds bytes.
    pub fn update(&mut self, bytes: &[u8]) {
        let mut c = self.0;
        for &b in bytes {
            let idx = ((c ^ b as u32) & 0xFF) as u8;
            c = TABLE.get(idx as usize).copied().unwrap_or(0) ^ (c >> 8);
        }
        self.0 = c;
    }
    /// Feeds the bit patterns of `f32` values (little-endian).
    pub fn update_f32(&mut self, values: &[f32]) {
        for v in values {
            self.update(&v.to_le_bytes());
        }
    }
    /// The CRC of everything fed so far.
    pub const fn finish(&self) -> u32 {
        self.0 ^ 0xFFFF_FFFF
    }
}

/// CRC-32 of `bytes` in one call.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut c = Crc32::new();
    c.update(bytes);
    c.finish()
}
