//! The kind of bad input is in the error's type, the words in its message: a bus config, an
//! output that is an input, an input file, a value handed to the plant.

use firmware_sim::can::BusConfig;
use firmware_sim::error::SimError;
use std::path::Path;

#[test]
fn each_kind_of_bad_input_has_its_variant() {
    let cfg: BusConfig = toml::from_str("bitrate = 5\n").unwrap();
    let e = cfg.validate().unwrap_err();
    assert!(
        matches!(&e, SimError::BadBusConfig(m) if m.starts_with("bus config: bitrate 5")),
        "{e:?}"
    );

    let log = Path::new("run.log");
    let e = firmware_sim::atomic::check_not_an_input(log, "--out", &[("candump log", log)])
        .unwrap_err();
    assert!(matches!(e, SimError::OutputRefused(_)), "{e:?}");

    let dir = tempfile::tempdir().unwrap();
    let state = dir.path().join("state.json");
    std::fs::write(&state, "{\"qpos\": 1}").unwrap();
    let e = firmware_sim::rollout::read_state(&state).err();
    assert!(matches!(e, Some(SimError::BadFile(_))), "{e:?}");

    let task = firmware_sim::plant::Task::parse("half-cheetah").unwrap();
    let assets = firmware_sim::plant::assets_dir().unwrap();
    let mut plant = firmware_sim::plant::Plant::new(task, &assets).unwrap();
    let e = plant.step(&[f64::NAN; 6]).unwrap_err();
    assert!(matches!(e, SimError::BadInput(_)), "{e:?}");
}
