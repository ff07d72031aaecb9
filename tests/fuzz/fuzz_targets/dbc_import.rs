//! Arbitrary bytes as a DBC file and its mapping (split at the first NUL byte), imported as
//! `run --delay can:NET.dbc` imports them: parsed, checked, and turned into a bus for 17
//! observations (and for none, as `bus --obs 0` does), then the bus is built; and the DBC
//! alone as `bus --dbc NET.dbc` analyses a message set. It must refuse or build, never panic.
#![no_main]
use firmware_sim::can::{CanBus, dbc};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let split = data.iter().position(|b| *b == 0).unwrap_or(data.len());
    // As the loader reads files: non-UTF-8 bytes become `?`.
    let text = |b: &[u8]| {
        b.iter().map(|&c| if c.is_ascii() { c as char } else { '?' }).collect::<String>()
    };
    let (dbc_text, map_text) = (text(&data[..split]), text(data.get(split + 1..).unwrap_or(&[])));
    // The DBC alone, as `bus --dbc NET.dbc` analyses it without a mapping file.
    if let Ok(net) = dbc::parse_dbc(&dbc_text, "fuzz.dbc")
        && let Ok(cfg) = dbc::bus_config(&net, &dbc::DbcMap::message_set_only(), 0, 0.05, "fuzz")
    {
        let _ = CanBus::new(cfg, 0, 1);
    }
    let Ok((net, map)) = dbc::parse(&dbc_text, "fuzz.dbc", &map_text, "fuzz.map.toml") else {
        return;
    };
    for obs in [17, 0] {
        if let Ok(cfg) = dbc::bus_config(&net, &map, obs, 0.05, "fuzz") {
            let _ = CanBus::new(cfg, obs, 1);
        }
    }
});
