//! Arbitrary bytes as a candump log, read as `replay --candump` reads one: line by line
//! (each line also alone), then decoded against the example HalfCheetah network with the
//! first byte choosing the emission rule and whether t0 comes from the log. It must refuse
//! or decode, never panic, and never allocate by what a timestamp says.
#![no_main]
use firmware_sim::can::dbc::DbcNetwork;
use firmware_sim::candump::{DecodeConfig, Decoder, Emission, frames_of, parse_line};
use libfuzzer_sys::fuzz_target;
use std::path::Path;
use std::sync::OnceLock;

/// The example network's bus for 17 observations every 50 ms, and whether it has a counter.
fn network() -> &'static (firmware_sim::can::BusConfig, bool) {
    static NET: OnceLock<(firmware_sim::can::BusConfig, bool)> = OnceLock::new();
    NET.get_or_init(|| {
        let net = DbcNetwork::example_half_cheetah().expect("the example network parses");
        (net.bus_config(17, 0.05).expect("and makes a bus"), net.map.counter.is_some())
    })
}

fuzz_target!(|data: &[u8]| {
    if let Ok(text) = std::str::from_utf8(data) {
        for line in text.lines() {
            let _ = parse_line(line);
        }
    }
    let flags = data.first().copied().unwrap_or(0);
    let emission = if flags & 1 == 1 { Emission::Counter } else { Emission::Timestamp };
    let t0 = (flags & 2 == 2).then_some(0.0);
    let (bus, counter) = network();
    let cfg = DecodeConfig::for_bus(bus, *counter, 17, 0.05, t0, Some(emission));
    let frames = frames_of(std::io::Cursor::new(data), Path::new("fuzz.log"));
    if let Ok(decoder) = Decoder::new(frames, cfg, "fuzz.log") {
        // A log may span up to DEFAULT_MAX_REPLAY_TICKS ticks (100,000), all decoded.
        for tick in decoder.take(100_000) {
            if tick.is_err() {
                break;
            }
        }
    }
});
