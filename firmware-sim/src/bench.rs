//! `firmware-sim bench`: plant steps/s, bus frames/s and closed-loop ticks/s for HalfCheetah
//! with the default CAN preset, measured in one run and printed as a table and JSON.

use crate::closed_loop::RunConfig;
use crate::delay::DelaySpec;
use crate::error::SimError;
use crate::plant::{Plant, Task, assets_dir};
use crate::rng::SimRng;
use serde::Serialize;
use std::time::Instant;

/// The default CAN preset the benchmark uses.
pub const BENCH_CAN: &str = "can:125k:load=0.8:offset=0.25:ber=2e-5";

/// Measured figures.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// Plant control ticks (frame_skip 5 MuJoCo steps each) per second.
    pub plant_steps_per_s: f64,
    /// Bus frames simulated per second of wall time.
    pub bus_frames_per_s: f64,
    /// Simulated bus seconds per wall second.
    pub bus_realtime_factor: f64,
    /// Closed-loop ticks per second, belief agent (plant + bus + filter + actor).
    pub closed_loop_ticks_per_s: f64,
    /// Closed-loop ticks per second with i.i.d. uniform:0:10 delays instead of the bus.
    pub closed_loop_uniform_ticks_per_s: f64,
    /// Ticks measured per figure.
    pub ticks: u64,
}

/// Runs the benchmark (`quick`: fewer ticks).
pub fn run(quick: bool) -> Result<BenchReport, SimError> {
    let task = Task::parse("half-cheetah")?;
    let ticks: u64 = if quick { 2_000 } else { 20_000 };
    let mut plant = Plant::new(task, &assets_dir()?)?;
    let mut rng = SimRng::new(0, 0);
    plant.reset(&mut rng);
    let start = Instant::now();
    for _ in 0..ticks {
        let a: Vec<f64> = (0..6).map(|_| rng.range(-1.0, 1.0)).collect();
        if plant.step(&a)?.truncated {
            plant.reset(&mut rng);
        }
    }
    let plant_steps_per_s = ticks as f64 / start.elapsed().as_secs_f64();

    let DelaySpec::Can(cfg) = DelaySpec::parse(BENCH_CAN, 10)? else {
        unreachable!("a CAN preset")
    };
    let mut bus = crate::can::CanBus::new(*cfg, 17, 0)?;
    let start = Instant::now();
    let period = 0.05;
    for t in 0..ticks {
        bus.emit(t, t as f64 * period, &[0.5; 17]);
        bus.advance_to((t + 1) as f64 * period);
    }
    let wall = start.elapsed().as_secs_f64();
    let bus_frames_per_s = bus.counters().frames_ok as f64 / wall;
    let bus_realtime_factor = ticks as f64 * period / wall;

    let episodes = (ticks / 1000).max(1) as usize;
    let closed = |delay: &str| -> Result<f64, SimError> {
        let blob = crate::models::default_blob(17, 6);
        let cfg = RunConfig { task, episodes, ..RunConfig::new("half-cheetah", delay, 10)? };
        let start = Instant::now();
        crate::closed_loop::run(&blob, &cfg)?;
        Ok((episodes * 1000) as f64 / start.elapsed().as_secs_f64())
    };
    Ok(BenchReport {
        plant_steps_per_s,
        bus_frames_per_s,
        bus_realtime_factor,
        closed_loop_ticks_per_s: closed(BENCH_CAN)?,
        closed_loop_uniform_ticks_per_s: closed("uniform:0:10")?,
        ticks,
    })
}

/// The report as a table.
pub fn text(r: &BenchReport) -> String {
    format!(
        "firmware-sim bench (HalfCheetah, one thread, {} ticks each; bus preset {BENCH_CAN})\n\
         plant                       {:>12.0} control ticks/s (5 MuJoCo steps each)\n\
         bus                         {:>12.0} frames/s ({:.0}x real time)\n\
         closed loop, CAN            {:>12.0} ticks/s (plant + bus + filter + actor)\n\
         closed loop, uniform:0:10   {:>12.0} ticks/s\n",
        r.ticks,
        r.plant_steps_per_s,
        r.bus_frames_per_s,
        r.bus_realtime_factor,
        r.closed_loop_ticks_per_s,
        r.closed_loop_uniform_ticks_per_s
    )
}
