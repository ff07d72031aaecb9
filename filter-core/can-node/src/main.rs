//! filter-core on a real CAN node: an STM32F405 (168 MHz, 8 MHz crystal) on its CAN1
//! (bxCAN, PB8 RX / PB9 TX through a transceiver) at the network's bitrate.
//!
//! - The signal table (`signals.rs`) is generated on the host from the network's DBC and
//!   mapping file: `firmware-sim can-table NET.dbc --map MAP.toml --out
//!   filter-core/can-node/src/signals.rs` (here the vehicle network of
//!   `firmware-sim/networks/`). Its sensor IDs become CAN1's acceptance filters.
//! - The RX interrupt (`CAN1_RX0`) only takes frames out of the FIFO into a
//!   `filter_core::can::RxQueue` (no allocation; a full queue drops the frame and counts it).
//! - A 50 ms timer tick (TIM2, polled) hands the queued frames to [`filter_core::can::Node`]:
//!   each frame's emission tick from its rolling counter, its signals into the observation,
//!   the completed observation to the delay filter; then the action from the belief, the
//!   actuator frames and a status frame (staleness, lag, lost, ...: docs/device.md, "On a
//!   vehicle") go out on the bus.
//! - The model is the shipped int8 HalfCheetah blob without its decoder, read in place from
//!   flash.
//!
//! Everything but the peripheral glue below (queue, counter unwrap, decode, tick, encode) is
//! `filter_core::can` and is tested on the host against firmware-sim's decoder, and in QEMU
//! against the host (the scripted node run of `filter-core/qemu-firmware`, on this node's
//! `signals.rs` and `node_config.rs`).
#![no_std]
#![no_main]

mod node_config;
#[rustfmt::skip]
mod signals;

use core::cell::RefCell;
use cortex_m::interrupt::Mutex;
use cortex_m_rt::entry;
use filter_core::can::{Node, Outgoing, Received, RxQueue};
use filter_core::{FilterConfig, LargeModel, Model};
use node_config::{PENDING, QUEUE, STATUS_ID, STEP_BUDGET, WINDOW};
use stm32f4xx_hal::{
    pac::{self, CAN1, interrupt},
    prelude::*,
    rcc::Config,
};

/// 4-byte alignment, so that the blob's tensors are read in place as `f32` and int8 rows.
#[repr(C, align(4))]
struct Aligned<T: ?Sized>(T);

static BLOB_ALIGNED: &Aligned<[u8]> =
    &Aligned(*include_bytes!(concat!(env!("OUT_DIR"), "/model.blob")));
static BLOB: &[u8] = &BLOB_ALIGNED.0;

/// APB1's clock, CAN1's time base.
const PCLK1_HZ: u32 = 42_000_000;

type Rx0 = bxcan::Rx0<stm32f4xx_hal::can::Can<CAN1>>;

static RX: Mutex<RefCell<Option<Rx0>>> = Mutex::new(RefCell::new(None));
/// The frames received since the last tick (a full queue, or a FIFO overrun, drops and
/// counts).
static QUEUED: Mutex<RefCell<RxQueue<QUEUE>>> = Mutex::new(RefCell::new(RxQueue::new()));

/// bxCAN's bit timing register for `bitrate` at `pclk1`: 14 time quanta a bit (sync 1,
/// segment 1 of 11, segment 2 of 2: sample point at 85.7%), jump width 1. `None` when the
/// bitrate does not divide the clock into whole quanta.
const fn bit_timing(pclk1: u32, bitrate: u32) -> Option<u32> {
    let quanta = 14;
    if bitrate == 0 || !pclk1.is_multiple_of(bitrate * quanta) {
        return None;
    }
    let brp = pclk1 / (bitrate * quanta);
    if brp == 0 || brp > 1024 {
        return None;
    }
    let (ts1, ts2, sjw) = (11u32, 2u32, 1u32);
    Some(((sjw - 1) << 24) | ((ts2 - 1) << 20) | ((ts1 - 1) << 16) | (brp - 1))
}

// The table's observation and action are the model's.
const _: () = {
    let dims = filter_core::Dims::of::<LargeModel>();
    assert!(dims.obs as usize == signals::OBS_LEN && dims.act as usize == signals::ACT_LEN);
};

const BTR: u32 = match bit_timing(PCLK1_HZ, signals::BITRATE) {
    Some(b) => b,
    None => panic!("the network's bitrate does not divide APB1's clock into 14 quanta a bit"),
};

#[interrupt]
fn CAN1_RX0() {
    cortex_m::interrupt::free(|cs| {
        let mut rx = RX.borrow(cs).borrow_mut();
        let Some(rx) = rx.as_mut() else { return };
        let mut queue = QUEUED.borrow(cs).borrow_mut();
        loop {
            match rx.receive() {
                Ok(frame) => {
                    let (id, extended) = match frame.id() {
                        bxcan::Id::Standard(s) => (u32::from(s.as_raw()), false),
                        bxcan::Id::Extended(e) => (e.as_raw(), true),
                    };
                    let payload = frame.data().map_or(&[][..], |d| d);
                    queue.push(Received::new(id, extended, payload));
                }
                Err(nb::Error::Other(_overrun)) => queue.count_dropped(),
                Err(nb::Error::WouldBlock) => break,
            }
        }
    });
}

fn frame_of(o: &Outgoing) -> Option<bxcan::Frame> {
    let data = bxcan::Data::new(o.data.get(..usize::from(o.len))?)?;
    let id: bxcan::Id = if o.extended {
        bxcan::ExtendedId::new(o.id)?.into()
    } else {
        bxcan::StandardId::new(u16::try_from(o.id).ok()?)?.into()
    };
    Some(bxcan::Frame::new_data(id, data))
}

/// Waits forever: a fault the node cannot act through (no model, no peripherals).
fn halt() -> ! {
    loop {
        cortex_m::asm::wfi();
    }
}

#[entry]
fn main() -> ! {
    let Some(dp) = pac::Peripherals::take() else { halt() };
    let mut rcc = dp.RCC.freeze(Config::hse(8.MHz()).sysclk(168.MHz()).pclk1(PCLK1_HZ.Hz()));
    let gpiob = dp.GPIOB.split(&mut rcc);
    let can = dp.CAN1.can((gpiob.pb9, gpiob.pb8), &mut rcc);
    let mut can = bxcan::Can::builder(can).set_bit_timing(BTR).leave_disabled();
    {
        // One acceptance filter bank per sensor message: only the observation's frames
        // reach the FIFO (and the interrupt).
        let mut filters = can.modify_filters();
        for (bank, m) in signals::SENSORS.iter().enumerate() {
            let mask = if m.extended {
                bxcan::ExtendedId::new(m.id)
                    .map(|id| bxcan::filter::Mask32::frames_with_ext_id(id, bxcan::ExtendedId::MAX))
            } else {
                u16::try_from(m.id)
                    .ok()
                    .and_then(bxcan::StandardId::new)
                    .map(|id| bxcan::filter::Mask32::frames_with_std_id(id, bxcan::StandardId::MAX))
            };
            if let Some(mask) = mask {
                filters.enable_bank(bank as u8, bxcan::Fifo::Fifo0, mask);
            }
        }
    }
    can.enable_interrupt(bxcan::Interrupt::Fifo0MessagePending);
    // Joins the bus after 11 recessive bits; until then frames wait in the mailboxes.
    let _ = can.enable_non_blocking();
    let (mut tx, rx0, _rx1) = can.split();
    cortex_m::interrupt::free(|cs| *RX.borrow(cs).borrow_mut() = Some(rx0));
    // SAFETY: unmasking an interrupt whose handler and shared state are set up above; the
    // handler touches only RX and QUEUED, through critical sections (no mask-based critical
    // section anywhere relies on this interrupt staying masked).
    unsafe {
        cortex_m::peripheral::NVIC::unmask(pac::Interrupt::CAN1_RX0);
    }

    let Ok(model) = Model::<LargeModel>::from_blob(BLOB) else { halt() };
    // The F405's step budget for the shipped model within the 50 ms period (docs/device.md).
    let config = FilterConfig { max_steps_per_tick: Some(STEP_BUDGET), ..FilterConfig::default() };
    let Ok(mut node) = Node::<LargeModel, WINDOW, { signals::OBS_LEN }, PENDING>::new(
        &model,
        config,
        &signals::SENSORS,
        &signals::ACTUATORS,
        (STATUS_ID, false),
    ) else {
        halt()
    };
    let mut timer = dp.TIM2.counter_hz(&mut rcc);
    if timer.start((1_000_000 / signals::PERIOD_US).Hz()).is_err() {
        halt()
    }
    let mut out = [Outgoing { id: 0, extended: false, len: 0, data: [0; 8] }; 4];
    loop {
        let _ = nb::block!(timer.wait());
        // The tick's frames, each taken out under a short critical section.
        while let Some(r) = cortex_m::interrupt::free(|cs| QUEUED.borrow(cs).borrow_mut().pop()) {
            node.receive(r.id, r.extended, r.payload());
        }
        let Ok((_action, n)) = node.tick(&mut out) else { continue };
        for o in out.iter().take(n) {
            if let Some(frame) = frame_of(o) {
                // A full set of mailboxes drops this tick's frame: the next tick's is newer.
                let _ = tx.transmit(&frame);
            }
        }
    }
}

/// Stops on a panic (none is reachable from input: `filter_core` never panics on it).
#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    halt()
}
