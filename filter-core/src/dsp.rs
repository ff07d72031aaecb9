//! The Armv7E-M DSP instructions the int8 kernel uses, as register-only inline assembly: the
//! one place in filter-core with `unsafe`.
//!
//! Why assembly: LLVM does not select `SMLAD` (two 16 x 16 products added to a 32-bit
//! accumulator in one cycle) or `SXTB16` (two bytes sign-extended to two halfwords) from
//! plain integer code, and their `core::arch::arm` intrinsics are unstable. With them the
//! int8 product does four multiply-accumulates in four instructions (two `SXTB16`, two
//! `SMLAD`) on one 32-bit load of four weight codes, where the portable kernel needs a byte
//! load and a 16-bit multiply-accumulate per weight.
//!
//! Why this is sound: each block is one instruction on values already in registers. No block
//! reads or writes memory or touches the stack (`SMLAD` may set the sticky Q flag, so only
//! the `SXTB16` blocks also claim `preserves_flags`), so `options(pure, nomem, nostack)`
//! holds and there is nothing to prove about pointers, alignment or aliasing.
//!
//! Why the results equal the portable kernel's bit for bit: `SMLAD` adds both products and
//! the accumulator modulo 2^32. The int8 kernels' sums are exact in `i32` (at most
//! [`INT8_BLOCK`](crate::tensor::INT8_BLOCK) products of `|q| <= 127` and `|p| <= 32767`
//! per block, below 2^31), and wrapping addition of integers whose exact total fits gives
//! that total whatever the order, so every intermediate wrap cancels. The QEMU kernel test
//! compares both kernels on random shapes, the checksum test the whole filter.
//!
//! Compiled only where the target has the DSP extension: `build.rs` sets `filter_core_dsp`
//! for `thumbv7em-*` (Cortex-M4, M7). Every other target, the host included, runs the
//! portable kernel, which stays the reference.
#![allow(unsafe_code)]

use core::arch::asm;

/// `SXTB16 d, w`: bytes 0 and 2 of `w`, each sign-extended, as the low and high halfword.
#[inline(always)]
pub(crate) fn sxtb16(w: u32) -> u32 {
    let d: u32;
    // SAFETY: one register-to-register instruction; no memory, stack or flags involved.
    unsafe {
        asm!("sxtb16 {d}, {w}", d = lateout(reg) d, w = in(reg) w,
            options(pure, nomem, nostack, preserves_flags))
    };
    d
}

/// `SXTB16 d, w, ROR #8`: bytes 1 and 3 of `w`, each sign-extended, as the low and high
/// halfword.
#[inline(always)]
pub(crate) fn sxtb16_ror8(w: u32) -> u32 {
    let d: u32;
    // SAFETY: one register-to-register instruction; no memory, stack or flags involved.
    unsafe {
        asm!("sxtb16 {d}, {w}, ror #8", d = lateout(reg) d, w = in(reg) w,
            options(pure, nomem, nostack, preserves_flags))
    };
    d
}

/// `SMLAD d, x, y, acc`: `acc + x.lo * y.lo + x.hi * y.hi` (signed halfwords, modulo 2^32).
#[inline(always)]
pub(crate) fn smlad(x: u32, y: u32, acc: i32) -> i32 {
    let d: i32;
    // SAFETY: one register-to-register instruction; no memory or stack involved. It may set
    // the sticky Q flag (APSR.Q) on a wrap, so the block does not claim `preserves_flags`.
    unsafe {
        asm!(
            "smlad {d}, {x}, {y}, {acc}",
            d = lateout(reg) d,
            x = in(reg) x,
            y = in(reg) y,
            acc = in(reg) acc,
            options(pure, nomem, nostack),
        )
    };
    d
}
