//! From QEMU instruction counts to a Cortex-M4F cycle range.
//!
//! QEMU counts instructions, not cycles: it models no pipeline, FPU latency or flash wait
//! states. So the bench measures the *mix* of instruction classes the filter executes (a
//! traced section of the firmware under `-d in_asm,exec,nochain`: every executed block, and
//! each block's instructions), prices each class with a documented cycle range for an
//! STM32F405 at 168 MHz, and applies the resulting cycles-per-instruction range to every
//! row's instruction count. Weights stream from flash: each weight read (one per
//! multiply-accumulate) may cost wait states on top.
//!
//! # Cost model (cycles; Cortex-M4 TRM, STM32F405 reference manual)
//! | class | low | high | why |
//! |---|---|---|---|
//! | integer ALU, IT, moves | 1 | 1 | single-cycle |
//! | MUL/MLA/UMULL | 1 | 1 | single-cycle multiplier |
//! | UDIV/SDIV | 2 | 12 | early termination |
//! | LDR/STR (one register) | 1 | 2 | 2, or 1 when pipelined with the neighbouring load/store |
//! | LDRD/STRD | 2 | 3 | |
//! | LDM/STM/PUSH/POP (N registers) | 1+N | 1+N | (+3 for a POP that loads PC, as a branch) |
//! | VLDR/VSTR | 1 | 2 | as LDR |
//! | VLDM/VSTM/VPUSH/VPOP (N registers) | 1+N | 1+N | |
//! | VADD/VSUB/VMUL/VNEG/VABS/VCVT/VMOV/VCMP/VMRS | 1 | 1 | |
//! | VMLA/VMLS/VFMA/VFMS | 3 | 3 | |
//! | VDIV/VSQRT | 14 | 14 | |
//! | branches (B, BL, BX, CBZ, ...) | 1 | 4 | 1 not taken; taken refills the 3-stage pipeline (1-3 more) |
//! | flash wait per weight read | 0 | 1.25 | 5 wait states at 168 MHz; the ART accelerator's 128-bit line holds 4 weights, so at worst one miss per 4 weights (low: every line hits) |
//! | flash wait per int8 weight read | 0 | 0.3125 | the same line holds 16 int8 weights: at worst one miss per 16 |
//!
//! Instruction fetches are taken as hidden by the ART's instruction cache (the hot loops are
//! short), and RAM accesses have no wait states on the STM32F405.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::Path;

/// Instruction classes, each with a cycle range per instruction (or per register moved).
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Class {
    /// Integer ALU, moves, compares, IT.
    Alu,
    /// Integer multiplies.
    Mul,
    /// Integer divides.
    Div,
    /// Single-register integer loads and stores.
    LoadStore,
    /// Doubleword integer loads and stores.
    LoadStoreDouble,
    /// Multi-register integer transfers (counted per instruction; registers separately).
    LoadStoreMultiple,
    /// Single-register FPU loads and stores.
    FpuLoadStore,
    /// Multi-register FPU transfers.
    FpuLoadStoreMultiple,
    /// FPU add, multiply, move, compare, convert.
    FpuArith,
    /// FPU multiply-accumulate.
    FpuMac,
    /// FPU divide and square root.
    FpuDivSqrt,
    /// Branches.
    Branch,
}

impl Class {
    /// Cycle range of one instruction of this class moving `regs` registers.
    pub fn cycles(self, regs: u32) -> (f64, f64) {
        let n = regs as f64;
        match self {
            Class::Alu | Class::Mul | Class::FpuArith => (1.0, 1.0),
            Class::Div => (2.0, 12.0),
            Class::LoadStore | Class::FpuLoadStore => (1.0, 2.0),
            Class::LoadStoreDouble => (2.0, 3.0),
            Class::LoadStoreMultiple | Class::FpuLoadStoreMultiple => (1.0 + n, 1.0 + n),
            Class::FpuMac => (3.0, 3.0),
            Class::FpuDivSqrt => (14.0, 14.0),
            Class::Branch => (1.0, 4.0),
        }
    }

    /// The class of a mnemonic (as QEMU's disassembler prints it), with the registers a
    /// multi-register transfer moves, from its operand text.
    pub fn of(mnemonic: &str, operands: &str) -> (Class, u32) {
        let m = mnemonic.split('.').next().unwrap_or(mnemonic);
        let regs = count_registers(operands);
        let class = if m.starts_with("vld") || m.starts_with("vst") {
            if m.starts_with("vldm") || m.starts_with("vstm") {
                Class::FpuLoadStoreMultiple
            } else {
                Class::FpuLoadStore
            }
        } else if m == "vpush" || m == "vpop" {
            Class::FpuLoadStoreMultiple
        } else if ["vmla", "vmls", "vnmla", "vnmls", "vfma", "vfms", "vfnma", "vfnms"].contains(&m)
        {
            Class::FpuMac
        } else if m == "vdiv" || m == "vsqrt" {
            Class::FpuDivSqrt
        } else if m.starts_with('v') {
            Class::FpuArith
        } else if m.starts_with("ldm") || m.starts_with("stm") || m == "push" || m == "pop" {
            Class::LoadStoreMultiple
        } else if m.starts_with("ldrd") || m.starts_with("strd") {
            Class::LoadStoreDouble
        } else if m.starts_with("ldr") || m.starts_with("str") {
            Class::LoadStore
        } else if m == "udiv" || m == "sdiv" {
            Class::Div
        } else if m.starts_with("mul")
            || m.starts_with("mla")
            || m.starts_with("smla")
            || m.starts_with("smul")
            || m.starts_with("mls")
            || m.ends_with("mull")
            || m.ends_with("mlal")
        {
            Class::Mul
        } else if is_branch(m) {
            Class::Branch
        } else {
            Class::Alu
        };
        // A POP that loads PC is also a taken branch; charge it as such in `add`.
        (class, regs)
    }
}

fn is_branch(m: &str) -> bool {
    const CONDS: [&str; 15] =
        ["eq", "ne", "cs", "hs", "cc", "lo", "mi", "pl", "vs", "vc", "hi", "ls", "ge", "lt", "gt"];
    if ["b", "bl", "bx", "blx", "cbz", "cbnz", "tbb", "tbh"].contains(&m) {
        return true;
    }
    m.strip_prefix('b').is_some_and(|c| CONDS.contains(&c) || c == "le" || c == "al")
}

/// Registers in a `{...}` list (ranges `r4-r7` expanded); 1 without a list.
fn count_registers(operands: &str) -> u32 {
    let (Some(a), Some(b)) = (operands.find('{'), operands.find('}')) else {
        return 1;
    };
    let list = &operands[a + 1..b];
    list.split(',')
        .map(|r| {
            let r = r.trim();
            match r.split_once('-') {
                Some((lo, hi)) => {
                    let num = |s: &str| s.trim_start_matches(char::is_alphabetic).parse::<u32>();
                    let width = if lo.starts_with('d') { 2 } else { 1 };
                    match (num(lo), num(hi)) {
                        (Ok(l), Ok(h)) if h >= l => width * (h - l + 1),
                        _ => width,
                    }
                }
                // A D register is two S words.
                None if r.starts_with('d') => 2,
                None => 1,
            }
        })
        .sum()
}

/// A translated block's instructions: class, registers moved, whether it loads PC.
type Block = Vec<(Class, u32, bool)>;

/// The executed instruction classes of a traced section.
#[derive(Clone, Debug, Default)]
pub struct InstructionMix {
    /// Instructions executed per class.
    pub counts: BTreeMap<Class, u64>,
    /// Cycle range of the section without flash waits.
    pub cycles: (f64, f64),
    /// Instructions executed.
    pub instructions: u64,
    /// POPs that loaded PC (charged a taken branch on top).
    pub pops_to_pc: u64,
}

impl InstructionMix {
    /// Reads a QEMU `-d in_asm,exec,nochain` log and counts the instructions of the blocks
    /// executed after the block at `begin` starts and before the block at `end` starts
    /// (each section between them; the markers' own blocks are not counted).
    pub fn from_qemu_log(log: &Path, begin: u64, end: u64) -> Result<InstructionMix, String> {
        let file = std::fs::File::open(log).map_err(|e| format!("{}: {e}", log.display()))?;
        // Block start address -> its instructions (class, registers, pops PC).
        let mut blocks: BTreeMap<u64, Block> = BTreeMap::new();
        let mut current: Option<(u64, Block)> = None;
        let mut mix = InstructionMix::default();
        let mut inside = false;
        let mut lo = 0.0;
        let mut hi = 0.0;
        for line in BufReader::new(file).lines() {
            let line = line.map_err(|e| format!("{}: {e}", log.display()))?;
            if let Some(rest) = line.strip_prefix("0x") {
                // "0x08000c50:  b580       push     {r7, lr}"
                let Some((addr, tail)) = rest.split_once(':') else { continue };
                let Ok(addr) = u64::from_str_radix(addr.trim(), 16) else { continue };
                let mut fields = tail.split_whitespace();
                // Skip the encoding: one or two hex half-words.
                let mut mnemonic = "";
                for f in fields.by_ref() {
                    if !f.chars().all(|c| c.is_ascii_hexdigit()) || f.len() > 4 {
                        mnemonic = f;
                        break;
                    }
                }
                let operands: String = fields.collect::<Vec<_>>().join(" ");
                let (class, regs) = Class::of(mnemonic, &operands);
                let pops_pc = mnemonic.starts_with("pop") && operands.contains("pc")
                    || mnemonic.starts_with("ldm") && operands.contains("pc");
                match &mut current {
                    Some((_, v)) => v.push((class, regs, pops_pc)),
                    None => current = Some((addr, vec![(class, regs, pops_pc)])),
                }
                continue;
            }
            if let Some((start, v)) = current.take() {
                blocks.insert(start, v);
            }
            if let Some(rest) = line.strip_prefix("Trace ") {
                // "Trace 0: 0x7f.. [00800408/08000c50/00000110/ff020200] symbol"
                let Some(inner) = rest.split_once('[').and_then(|(_, r)| r.split_once(']')) else {
                    continue;
                };
                let Some(pc) = inner.0.split('/').nth(1) else { continue };
                let Ok(pc) = u64::from_str_radix(pc, 16) else { continue };
                if pc == begin {
                    inside = true;
                    continue;
                }
                if pc == end {
                    inside = false;
                    continue;
                }
                if !inside {
                    continue;
                }
                let Some(block) = blocks.get(&pc) else {
                    return Err(format!("executed block {pc:#x} was never translated"));
                };
                for (class, regs, pops_pc) in block {
                    *mix.counts.entry(*class).or_default() += 1;
                    mix.instructions += 1;
                    let (l, h) = class.cycles(*regs);
                    lo += l;
                    hi += h;
                    if *pops_pc {
                        mix.pops_to_pc += 1;
                        let (l, h) = Class::Branch.cycles(1);
                        lo += l + 2.0;
                        hi += h;
                    }
                }
            }
        }
        mix.cycles = (lo, hi);
        if mix.instructions == 0 {
            return Err("the traced section executed no instructions (markers not found?)".into());
        }
        Ok(mix)
    }

    /// Cycles per instruction range of the section (flash waits excluded).
    pub fn cpi(&self) -> (f64, f64) {
        let n = self.instructions as f64;
        (self.cycles.0 / n, self.cycles.1 / n)
    }
}

/// Flash wait cycles per weight read (one per multiply-accumulate): low, high.
pub const FLASH_WAIT_PER_WEIGHT: (f64, f64) = (0.0, 1.25);

/// Core clock of the STM32F405 the estimate is for.
pub const CLOCK_HZ: f64 = 168e6;

/// Flash wait cycles per int8 weight read: low, high (16 weights per 128-bit line).
pub const FLASH_WAIT_PER_INT8_WEIGHT: (f64, f64) = (0.0, 1.25 / 4.0);

/// Cycle range for `instructions` with `macs` f32 weight reads, at the traced mix's CPI.
pub fn cycle_range(mix: &InstructionMix, instructions: f64, macs: f64) -> (f64, f64) {
    cycle_range_with(mix, instructions, macs, FLASH_WAIT_PER_WEIGHT)
}

/// [`cycle_range`] with `wait` flash wait cycles (low, high) per weight read.
pub fn cycle_range_with(
    mix: &InstructionMix,
    instructions: f64,
    macs: f64,
    wait: (f64, f64),
) -> (f64, f64) {
    let (lo, hi) = mix.cpi();
    (instructions * lo + macs * wait.0, instructions * hi + macs * wait.1)
}

/// The Cortex-M7 profile's clock: an STM32H7 at 480 MHz.
pub const M7_CLOCK_HZ: f64 = 480e6;

/// Flash wait cycles per int8 weight on the Cortex-M7 profile: low, high. Low: every weight
/// hits the 16 KB L1 data cache or sits in TCM. High: every 32-byte cache line of 32 codes
/// misses and costs about 16 core cycles to fill from the STM32H7's flash (a 256-bit flash
/// word at 2-3 wait states of its 240 MHz AXI clock, RM0433, plus the bus), 0.5 per weight.
pub const M7_FLASH_WAIT_PER_INT8_WEIGHT: (f64, f64) = (0.0, 0.5);

/// Cycle range on the Cortex-M7 profile for `instructions` with `macs` int8 weight reads.
///
/// The M7 (ARM Cortex-M7 TRM, r1p2) has a six-stage, dual-issue pipeline: two instructions
/// retire per cycle when they pair (e.g. a load with an ALU or multiply-accumulate
/// instruction, as the int8 kernel's LDR, SXTB16 and SMLAD do), single-cycle SMLAD/SXTB16,
/// and 64-bit loads. Low: every instruction pairs, 0.5 cycles each, no waits. High: no
/// instruction pairs and each costs what it costs on the Cortex-M4 (the traced M4 mix's
/// upper CPI, which already charges taken branches 4 cycles), plus
/// [`M7_FLASH_WAIT_PER_INT8_WEIGHT`]. Published figures put the M7 near 2.1 DMIPS/MHz
/// against the M4's 1.25, so the truth sits inside this range, nearer the low end.
pub fn m7_cycle_range(mix: &InstructionMix, instructions: f64, macs: f64) -> (f64, f64) {
    let hi = cycle_range_with(mix, instructions, macs, M7_FLASH_WAIT_PER_INT8_WEIGHT).1;
    (0.5 * instructions, hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_of_common_mnemonics() {
        assert_eq!(Class::of("vldr", "s1, [r4, #16]").0, Class::FpuLoadStore);
        assert_eq!(Class::of("vmul.f32", "s1, s2, s3").0, Class::FpuArith);
        assert_eq!(Class::of("vmla.f32", "s1, s2, s3").0, Class::FpuMac);
        assert_eq!(Class::of("vdiv.f32", "s1, s2, s3").0, Class::FpuDivSqrt);
        assert_eq!(Class::of("ldr.w", "r0, [r9, #4]").0, Class::LoadStore);
        assert_eq!(Class::of("push.w", "{r8, r9, r10, r11}"), (Class::LoadStoreMultiple, 4));
        assert_eq!(Class::of("vpush", "{d8-d11}"), (Class::FpuLoadStoreMultiple, 8));
        assert_eq!(Class::of("vldmia", "r0!, {s0, s1, s2}"), (Class::FpuLoadStoreMultiple, 3));
        assert_eq!(Class::of("bne.w", "#0x8000").0, Class::Branch);
        assert_eq!(Class::of("bls", "#0x8000").0, Class::Branch);
        assert_eq!(Class::of("bic", "r1, r1, #12").0, Class::Alu);
        assert_eq!(Class::of("bfi", "r1, r2, #0, #4").0, Class::Alu);
        assert_eq!(Class::of("cbz", "r0, #0x8000").0, Class::Branch);
        assert_eq!(Class::of("umull", "r0, r1, r2, r3").0, Class::Mul);
        assert_eq!(Class::of("adds", "r0, r1").0, Class::Alu);
    }
}
