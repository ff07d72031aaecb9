//! CAN frame bit streams: exact bit counts including data-dependent stuffing.
//!
//! Classic CAN (ISO 11898-1): the stuffed region is SOF, arbitration, control, data and the
//! 15-bit CRC; after five equal bits the transmitter inserts one complementary bit, which
//! itself starts the next run. Then CRC delimiter, ACK slot, ACK delimiter, 7 EOF bits and
//! 3 bits of interframe space follow unstuffed (13 bits).
//!
//! CAN FD: dynamic stuffing covers SOF through the data field; the stuff-count field (4 bits)
//! and the CRC (17 bits up to 16 data bytes, 21 above) carry fixed stuff bits, one before the
//! stuff count and one after every 4 bits, so their length does not depend on the data. The
//! bit rate switches to the data rate at BRS and back after the CRC delimiter.

/// Bit times of a frame, split by bit rate.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct FrameBits {
    /// Bits sent at the nominal (arbitration) rate, interframe space included.
    pub nominal: u32,
    /// Bits sent at the data rate (CAN FD with bit-rate switch only; 0 for classic).
    pub data: u32,
    /// Of all bits, how many were stuff bits.
    pub stuff: u32,
}

impl FrameBits {
    /// Duration in seconds.
    pub fn seconds(&self, nominal_rate: f64, data_rate: f64) -> f64 {
        self.nominal as f64 / nominal_rate
            + if self.data > 0 { self.data as f64 / data_rate } else { 0.0 }
    }
}

/// How a bus times its frames: classic or FD, and the bit rates. Everything a frame's
/// length and duration depend on besides its ID and payload (a bus configuration hands it
/// out once: `BusConfig::timing`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BitTiming {
    /// CAN FD frames (else classic).
    pub fd: bool,
    /// Nominal (arbitration) bit rate, bits per second.
    pub nominal_rate: f64,
    /// Data-phase bit rate (CAN FD); the bit-rate switch is on when it exceeds the nominal.
    pub data_rate: f64,
}

impl BitTiming {
    /// Exact bits of a frame with this ID and payload.
    pub fn frame_bits(&self, id: CanId, data: &[u8]) -> FrameBits {
        if self.fd {
            fd_frame_bits(id.id, id.extended, data, self.data_rate > self.nominal_rate)
        } else {
            classic_frame_bits(id.id, id.extended, data)
        }
    }

    /// Duration of a frame of `bits`, seconds.
    pub fn seconds(&self, bits: FrameBits) -> f64 {
        bits.seconds(self.nominal_rate, self.data_rate)
    }
}

fn push_bits(out: &mut Vec<bool>, value: u64, n: u32) {
    for i in (0..n).rev() {
        out.push((value >> i) & 1 == 1);
    }
}

/// CRC-15/CAN (polynomial 0x4599) over a bit sequence.
pub fn crc15(bits: &[bool]) -> u16 {
    let mut crc: u16 = 0;
    for &b in bits {
        let next = b ^ ((crc >> 14) & 1 == 1);
        crc = (crc << 1) & 0x7FFF;
        if next {
            crc ^= 0x4599;
        }
    }
    crc
}

/// Number of stuff bits the transmitter inserts into `bits`.
pub fn stuff_count(bits: &[bool]) -> u32 {
    let mut count = 0;
    let mut run = 0;
    let mut last = None;
    for &b in bits {
        if Some(b) == last {
            run += 1;
        } else {
            run = 1;
            last = Some(b);
        }
        if run == 5 {
            count += 1;
            // The stuff bit is the complement and starts a new run of length 1.
            last = Some(!b);
            run = 1;
        }
    }
    count
}

/// The unstuffed bits of a classic data frame from SOF through the CRC.
pub fn classic_stuffable_bits(id: u32, extended: bool, data: &[u8]) -> Vec<bool> {
    let mut bits = vec![false]; // SOF (dominant)
    if extended {
        push_bits(&mut bits, (id >> 18) as u64 & 0x7FF, 11);
        bits.push(true); // SRR (recessive)
        bits.push(true); // IDE (recessive: extended)
        push_bits(&mut bits, id as u64 & 0x3FFFF, 18);
        bits.push(false); // RTR (data frame)
        bits.push(false); // r1
        bits.push(false); // r0
    } else {
        push_bits(&mut bits, id as u64 & 0x7FF, 11);
        bits.push(false); // RTR
        bits.push(false); // IDE (dominant: base)
        bits.push(false); // r0
    }
    push_bits(&mut bits, data.len().min(8) as u64, 4);
    for byte in data.iter().take(8) {
        push_bits(&mut bits, *byte as u64, 8);
    }
    let crc = crc15(&bits);
    push_bits(&mut bits, crc as u64, 15);
    bits
}

/// Exact bit times of a classic data frame with this ID and payload (at most 8 bytes), the
/// 3-bit interframe space included.
pub fn classic_frame_bits(id: u32, extended: bool, data: &[u8]) -> FrameBits {
    let bits = classic_stuffable_bits(id, extended, data);
    let stuff = stuff_count(&bits);
    FrameBits { nominal: bits.len() as u32 + stuff + 13, data: 0, stuff }
}

/// Worst-case bit times of a classic frame with `s` data bytes (Davis et al. 2007):
/// `g + 8s + 13 + floor((g + 8s - 1) / 4)` with `g` = 34 (11-bit IDs) or 54 (29-bit IDs).
pub fn classic_worst_case_bits(extended: bool, s: u32) -> u32 {
    let g = if extended { 54 } else { 34 };
    g + 8 * s + 13 + (g + 8 * s - 1) / 4
}

/// The CAN FD data lengths (DLC 0..15).
pub const FD_LENGTHS: [usize; 16] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64];

/// The smallest valid CAN FD payload length holding `n` bytes (`None` above 64).
pub fn fd_length(n: usize) -> Option<usize> {
    FD_LENGTHS.iter().copied().find(|l| *l >= n)
}

/// Exact bit times of a CAN FD frame (payload padded with zeros to a valid length), with the
/// bit-rate switch if `brs`.
pub fn fd_frame_bits(id: u32, extended: bool, data: &[u8], brs: bool) -> FrameBits {
    let len = fd_length(data.len()).unwrap_or(64);
    let dlc = FD_LENGTHS.iter().position(|l| *l == len).unwrap_or(15) as u64;
    let mut arb = vec![false]; // SOF
    if extended {
        push_bits(&mut arb, (id >> 18) as u64 & 0x7FF, 11);
        arb.push(true); // SRR
        arb.push(true); // IDE
        push_bits(&mut arb, id as u64 & 0x3FFFF, 18);
        arb.push(false); // RRS
    } else {
        push_bits(&mut arb, id as u64 & 0x7FF, 11);
        arb.push(false); // RRS
        arb.push(false); // IDE
    }
    arb.push(true); // FDF
    arb.push(false); // res
    arb.push(brs); // BRS
    let arb_len = arb.len();
    let mut all = arb;
    all.push(false); // ESI (error active)
    push_bits(&mut all, dlc, 4);
    for i in 0..len {
        push_bits(&mut all, *data.get(i).unwrap_or(&0) as u64, 8);
    }
    // Dynamic stuffing over SOF..data; attribute stuff bits to the phase they fall in.
    let stuff_arb = stuff_count(&all[..arb_len]);
    let stuff_all = stuff_count(&all);
    let crc_len = if len <= 16 { 17 } else { 21 };
    let fixed_stuff = (4 + crc_len) / 4 + 1; // one before the stuff count, one per 4 bits
    let data_phase =
        (all.len() - arb_len) as u32 + (stuff_all - stuff_arb) + 4 + crc_len + fixed_stuff + 1; // + CRC delimiter
    let nominal = arb_len as u32 + stuff_arb + 1 + 1 + 7 + 3; // ACK, ACK delim, EOF, IFS
    if brs {
        FrameBits { nominal, data: data_phase, stuff: stuff_all + fixed_stuff }
    } else {
        FrameBits { nominal: nominal + data_phase, data: 0, stuff: stuff_all + fixed_stuff }
    }
}

/// A CAN identifier: 11-bit (base) or 29-bit (extended). Ordered by arbitration priority:
/// the bits on the wire decide, so a base frame beats an extended frame whose first 11 bits
/// are equal (its RTR/RRS bit is dominant where the extended frame sends the recessive SRR),
/// and IDs of one format compare by value.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, serde::Serialize)]
pub struct CanId {
    /// The identifier's value (at most 0x7FF base, 0x1FFFFFFF extended).
    pub id: u32,
    /// 29-bit identifier.
    pub extended: bool,
}

impl CanId {
    /// An identifier of the given format.
    pub fn new(id: u32, extended: bool) -> CanId {
        CanId { id, extended }
    }

    /// The key arbitration compares (lower wins): the first 11 bits, then the SRR/IDE bits
    /// (dominant for base frames), then the 18 extension bits.
    pub fn priority(self) -> u64 {
        if self.extended {
            ((self.id as u64 >> 18) & 0x7FF) << 32 | 1 << 31 | (self.id as u64 & 0x3FFFF)
        } else {
            (self.id as u64 & 0x7FF) << 32
        }
    }

    /// Hex as candump writes it: 3 digits for base IDs, 8 for extended.
    pub fn hex(self) -> String {
        if self.extended { format!("{:08X}", self.id) } else { format!("{:03X}", self.id) }
    }

    /// Hex for reports: `0x123` or `0x12345678` (extended).
    pub fn label(self) -> String {
        if self.extended { format!("{:#010x}", self.id) } else { format!("{:#05x}", self.id) }
    }
}

impl PartialOrd for CanId {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for CanId {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.priority().cmp(&other.priority())
    }
}
