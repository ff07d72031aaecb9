//! The `firmware-sim` command line.
use clap::{Parser, Subcommand};
use firmware_sim::atomic::{
    check_owned, clean_stale_temporaries_for, replace_dir, temporary_for, write_atomic,
};
use firmware_sim::closed_loop::{self, Agent, RunConfig};
use firmware_sim::delay::DelaySpec;
use firmware_sim::plant::{Plant, Task, assets_dir};
use firmware_sim::{SimError, bus_report, models, replay};
use std::path::{Path, PathBuf};

/// MuJoCo plant -> CAN-like bus -> filter-core -> actuators: the regression run before you
/// flash. Errors print one line and exit with code 2.
#[derive(Parser)]
#[command(name = "firmware-sim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(clap::Args)]
struct RunArgs {
    /// Weight blob (filter-core format). Default: the shipped trained model for HalfCheetah
    /// (models/), else a deterministic random-weight model (labelled untrained in the output).
    #[arg(long)]
    model: Option<PathBuf>,
    /// Task: half-cheetah, hopper, walker2d, reacher, swimmer, inverted-double-pendulum, or
    /// gymnasium's id (HalfCheetah-v5); add -pos for the positions-only variant.
    #[arg(long, default_value = "half-cheetah")]
    task: String,
    /// Delay model: fixed:N, uniform:A:B, gauss:MU:SIGMA, can:RATE[:load=F:ber=F:drop=F:fd:
    /// data=RATE:mb=N:fifo:offset=F:ext], or can:bus.toml.
    #[arg(long, default_value = "can:125k:load=0.8:offset=0.25:ber=2e-5")]
    delay: String,
    /// Max delay D in ticks: frames older than this are refused as too late. Default 10, or
    /// the window a stack blob was trained for.
    #[arg(long = "max-delay")]
    max_delay: Option<u32>,
    /// Episodes.
    #[arg(long, default_value_t = 5)]
    episodes: usize,
    /// Seed (plant resets, bus, filter samples): same seed, same numbers.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Controller: belief (the delay-aware filter), memoryless (newest frame as if current),
    /// wait (zero action until a newer frame), stack (last D + 1 frames with flags; needs a
    /// --method stack blob). Default: stack for a stack blob, else belief.
    #[arg(long, value_enum)]
    agent: Option<Agent>,
    /// Output folder for summary.json, steps.csv (and plot.png).
    #[arg(long, default_value = "sim-out")]
    out: PathBuf,
    /// Also write plot.png (returns per episode, delay histogram, belief vs truth).
    #[arg(long)]
    plot: bool,
    /// Observation index whose decoded belief goes into steps.csv and the plot.
    #[arg(long, default_value_t = 0)]
    signal: usize,
    /// Gaussian noise of this variance (the paper's alpha, e.g. 0.6) added to every
    /// component of the normalised action before the plant, clipped to [-1, 1]: a
    /// stochastic task. Default: none.
    #[arg(long = "action-noise", value_name = "VARIANCE")]
    action_noise: Option<f64>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Run a trained blob on a task other than the one its provenance names.
    #[arg(long)]
    force: bool,
    /// Act on a sample of the actor's distribution (keyed by --seed, as the trainer's
    /// collection acts) instead of its mean: the policy the training episodes ran, for
    /// comparing it with the mean-action policy a device runs. Recorded in summary.json.
    #[arg(long = "sample-actions")]
    sample_actions: bool,
    /// The delay filter's step budget: at most N model steps in a tick (N >= 3); late
    /// frames that need more recompute are caught up over the next ticks (see the summary's
    /// health line). Default: unlimited.
    #[arg(long = "step-budget")]
    step_budget: Option<u32>,
    /// Also write every frame the bus carried as a candump log (can-utils' `candump -l`
    /// format: `(seconds) can0 ID#DATA`; the bus clock from 0). Needs a CAN delay model.
    #[arg(long = "log-candump")]
    log_candump: Option<PathBuf>,
    /// Also write video.gif: one episode rendered headless by MuJoCo (EGL) from the task's
    /// tracking camera, the filter's belief drawn as a translucent blue ghost (blobs with a
    /// decoder), with tick, delay, staleness, lag and return on top.
    #[arg(long)]
    video: bool,
    /// Video container: gif (no tool needed) or mp4 (needs ffmpeg on PATH).
    #[arg(long = "video-format", value_enum, default_value = "gif", requires = "video")]
    video_format: firmware_sim::video::VideoFormat,
    /// Episode the video shows (0-based).
    #[arg(long = "video-episode", default_value_t = 0, requires = "video")]
    video_episode: usize,
    /// Video frame size WIDTHxHEIGHT, 32x32 to 640x480.
    #[arg(long = "video-size", default_value = "320x240", value_parser = firmware_sim::video::parse_size, requires = "video")]
    video_size: (u32, u32),
    /// Video frames per second, 1 to 50 (real time where --video-max-frames allows).
    #[arg(long = "video-fps", default_value_t = 20, requires = "video")]
    video_fps: u32,
    /// At most this many video frames (1 to 3000); a longer episode is subsampled and
    /// plays faster (the overlay says how much).
    #[arg(long = "video-max-frames", default_value_t = 600, requires = "video")]
    video_max_frames: usize,
    /// Show only the episode's first SECONDS of plant time (default: the whole episode).
    #[arg(long = "video-seconds", requires = "video")]
    video_seconds: Option<f64>,
}

impl RunArgs {
    /// The `--video*` options, if `--video` was given.
    fn video(&self) -> Option<firmware_sim::video::VideoOptions> {
        self.video.then_some(firmware_sim::video::VideoOptions {
            format: self.video_format,
            episode: self.video_episode,
            size: self.video_size,
            fps: self.video_fps,
            max_frames: self.video_max_frames,
            seconds: self.video_seconds,
        })
    }
}

/// A step budget as the command line gives it: at least filter-core's minimum.
fn check_budget(budget: Option<u32>) -> Result<Option<u32>, SimError> {
    firmware_sim::closed_loop::check_step_budget(budget).map(|()| budget)
}

#[derive(Subcommand)]
enum Command {
    /// Run the closed loop plant -> bus -> filter-core -> actuators (the default command).
    Run(RunArgs),
    /// Bus load analysis: per-message response times against the worst-case analysis.
    Bus {
        /// Bus configuration: a TOML file or a preset such as can:500k:load=0.6 (or a DBC
        /// network: can:net.dbc, can:example-half-cheetah).
        #[arg(long, default_value = "can:500k:load=0.6", conflicts_with = "dbc")]
        config: String,
        /// A DBC network instead of --config: its messages, senders and cycle times, with
        /// the mapping file --map.
        #[arg(long)]
        dbc: Option<PathBuf>,
        /// The DBC's mapping file (default: NET.map.toml beside NET.dbc; without one, the
        /// DBC's periodic messages are analysed alone, with no observation).
        #[arg(long, requires = "dbc")]
        map: Option<PathBuf>,
        /// Simulated seconds.
        #[arg(long, default_value_t = 10.0)]
        seconds: f64,
        /// Observation signals the sensor nodes carry (0: none; the bus carries only its other
        /// messages).
        #[arg(long, default_value_t = 17)]
        obs: usize,
        /// Control (sampling) period, milliseconds.
        #[arg(long = "period-ms", default_value_t = 50.0)]
        period_ms: f64,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Feed a recorded bus log (JSON lines, see README) through the filter.
    Replay {
        /// Weight blob (default: the built-in random model for --obs/--act).
        #[arg(long)]
        model: Option<PathBuf>,
        /// The log (JSON lines, see README), or use --candump.
        #[arg(long, required_unless_present = "candump")]
        log: Option<PathBuf>,
        /// Output: per-tick belief features and actions, JSON lines.
        #[arg(long, default_value = "beliefs.jsonl")]
        out: PathBuf,
        /// Observation size for the default model.
        #[arg(long, default_value_t = 17)]
        obs: usize,
        /// Action size for the default model.
        #[arg(long, default_value_t = 6)]
        act: usize,
        /// Filter seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// The filter's step budget (as for run); default unlimited.
        #[arg(long = "step-budget")]
        step_budget: Option<u32>,
        /// Read a candump log (can-utils' format) instead of --log, decoding the
        /// observation messages with --dbc and its mapping.
        #[arg(long, conflicts_with = "log", requires = "dbc")]
        candump: Option<PathBuf>,
        /// The DBC network of --candump.
        #[arg(long)]
        dbc: Option<PathBuf>,
        /// Its mapping file (default: NET.map.toml beside NET.dbc).
        #[arg(long, requires = "dbc")]
        map: Option<PathBuf>,
        /// How a candump frame's emission tick is found: from the mapping's counter signal
        /// (exact; the default when the mapping names one) or from its timestamp (the
        /// control period it was seen in; ignores delays).
        #[arg(long, value_enum)]
        emission: Option<firmware_sim::candump::Emission>,
        /// Control period of a candump replay, milliseconds.
        #[arg(long = "period-ms", default_value_t = 50.0)]
        period_ms: f64,
        /// Time of tick 0 in the candump log, seconds (default: the start of the control
        /// period of the log's first frame: 0 for run --log-candump's logs, the first
        /// frame's period for `candump -l` logs with epoch timestamps).
        #[arg(long)]
        t0: Option<f64>,
        /// The interface of a candump log to decode (e.g. can1): frames on others are
        /// skipped and counted. Without it a log holding two interfaces is refused.
        #[arg(long, requires = "candump")]
        interface: Option<String>,
        /// The filter's window D (ticks).
        #[arg(long = "max-delay")]
        max_delay: Option<u32>,
        /// Most control ticks a --candump replay covers, from tick 0 to the log's last frame
        /// (one output line each): a frame later than that is refused.
        #[arg(long = "max-ticks", requires = "candump", default_value_t = firmware_sim::candump::DEFAULT_MAX_REPLAY_TICKS)]
        max_ticks: u64,
    },
    /// Benchmark: plant steps/s, bus frames/s, closed-loop ticks/s (table and JSON).
    Bench {
        /// Fewer ticks (a smoke run).
        #[arg(long)]
        quick: bool,
        /// Also write the figures as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Replay logged actuator commands through the plant from a given state (no reset noise).
    Rollout {
        /// Task (as for run).
        #[arg(long)]
        task: String,
        /// State file {"qpos": [...], "qvel": [...]}, applied as gymnasium's set_state.
        #[arg(long)]
        state: PathBuf,
        /// Actions CSV: one row per step, comma-separated, no header.
        #[arg(long)]
        actions: PathBuf,
        /// Output CSV: step,obs_0..obs_{n-1},reward,terminated,truncated (17 digits).
        #[arg(long, default_value = "obs.csv")]
        out: PathBuf,
    },
    /// A CAN node's signal table from a DBC and its mapping, as Rust constants of
    /// filter_core::can's types (sensor messages decoding into the observation, the mapping's
    /// actuator messages, the bitrate): what the node firmware includes.
    CanTable {
        /// The DBC network.
        dbc: PathBuf,
        /// Its mapping file (default: NET.map.toml beside NET.dbc).
        #[arg(long)]
        map: Option<PathBuf>,
        /// Task whose observation and action the mapping carries (as for run).
        #[arg(long, default_value = "half-cheetah")]
        task: String,
        /// Output Rust file.
        #[arg(long, default_value = "signals.rs")]
        out: PathBuf,
    },
}

/// Fails at once if `path`'s folder cannot be made or written (so a bad output path is
/// reported before any work, not after it).
fn check_writable(path: &Path) -> Result<(), SimError> {
    firmware_sim::atomic::check_replaceable(path)?;
    firmware_sim::run_files::check_not_a_run_file(path, "output")?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    let probe = temporary_for(path);
    std::fs::write(&probe, b"").map_err(|e| SimError::Io(path.to_path_buf(), e))?;
    let _ = std::fs::remove_file(probe);
    Ok(())
}

/// Most episodes of one run.
const MAX_EPISODES: usize = 100_000;
/// Longest simulated bus time, seconds.
const MAX_BUS_SECONDS: f64 = 3600.0;

fn run_command(a: RunArgs) -> Result<(), SimError> {
    let task = Task::parse(&a.task)?;
    let step_budget = check_budget(a.step_budget)?;
    if !(1..=MAX_EPISODES).contains(&a.episodes) {
        return Err(SimError::BadOption(format!(
            "--episodes {} is out of range: it takes 1 to {MAX_EPISODES}",
            a.episodes
        )));
    }
    let plant = Plant::new(task, &assets_dir()?)?;
    let stacked = |blob: &[u8]| match filter_core::Weights::parse(blob).map(|w| w.input) {
        Ok(filter_core::Input::Stack { window }) => Some(window),
        _ => None,
    };
    let blob = match (&a.model, a.agent) {
        (Some(p), _) => models::read_blob_file(p)?,
        (None, Some(Agent::Stack)) => models::default_stack_blob(
            plant.obs_dim(),
            plant.act_dim(),
            a.max_delay.unwrap_or(10) + 1,
        ),
        (None, _) => models::shipped_blob(task)
            .map_or_else(|| models::default_blob(plant.obs_dim(), plant.act_dim()), <[u8]>::to_vec),
    };
    if let Ok(w) = filter_core::Weights::parse(&blob) {
        models::check_blob_task(&w, task, a.force)?;
    }
    let window = stacked(&blob);
    let agent = a.agent.unwrap_or(if window.is_some() { Agent::Stack } else { Agent::Belief });
    let max_delay = a.max_delay.unwrap_or(window.map_or(10, |w| w.saturating_sub(1)));
    let delay = DelaySpec::parse(&a.delay, max_delay)?;
    if !models::SUPPORTED_D.contains(&max_delay) {
        return Err(SimError::BadOption(format!(
            "--max-delay {max_delay} is not compiled in; use one of {:?}",
            models::SUPPORTED_D
        )));
    }
    if a.signal >= plant.obs_dim() {
        return Err(SimError::BadOption(format!(
            "--signal {} but {} has {} observations",
            a.signal,
            task.name(),
            plant.obs_dim()
        )));
    }
    let cfg = RunConfig {
        task,
        delay_label: a.delay.clone(),
        delay,
        max_delay,
        episodes: a.episodes,
        seed: a.seed,
        agent,
        signal: a.signal,
        progress: !a.quiet && std::io::IsTerminal::is_terminal(&std::io::stderr()),
        explore: a.sample_actions,
        time_limit: None,
        step_budget,
        surprise: true,
        log_bus: a.log_candump.is_some(),
        video_episode: a.video().map(|v| v.episode),
        action_noise: a.action_noise,
    };
    firmware_sim::closed_loop::check_action_noise(cfg.action_noise)?;
    if let Some(p) = &a.log_candump {
        if !matches!(cfg.delay, DelaySpec::Can(_) | DelaySpec::CanDbc(_)) {
            return Err(SimError::BadOption(format!(
                "--log-candump needs a CAN bus delay model (can:...), not `{}`",
                a.delay
            )));
        }
        check_writable(p)?;
        // Not a file the run has read (its DBC, mapping or bus TOML, parsed with the delay
        // model above), nor one of the run's own outputs, nor its model: all checked now,
        // before the simulation, so a refusal leaves --out as it was.
        firmware_sim::inputs::check_output(p)?;
        let outputs: Vec<PathBuf> = RUN_OUTPUTS.iter().map(|f| a.out.join(f)).collect();
        let mut inputs: Vec<(&str, &Path)> =
            outputs.iter().map(|o| ("run's output", o.as_path())).collect();
        inputs.push(("--out folder", a.out.as_path()));
        if let Some(m) = &a.model {
            inputs.push(("--model", m.as_path()));
        }
        firmware_sim::atomic::check_not_an_input(p, "--log-candump", &inputs)?;
    }
    // The output folder is written as a unit: staged beside it, renamed in at the end. Check
    // it (and make the stage) before any simulation runs, so a bad --out fails at once.
    check_owned(&a.out, RUN_OUTPUTS)?;
    // The renderer opens its GL context now, so a machine without EGL fails before the run.
    let mut renderer = match a.video() {
        Some(v) => {
            v.check(a.episodes)?;
            let renderer = firmware_sim::video::SceneRenderer::new(task, &assets_dir()?, v.size)?;
            Some((renderer, plant.dt()))
        }
        None => None,
    };
    let parent = a.out.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| SimError::Io(parent.to_path_buf(), e))?;
    clean_stale_temporaries_for(&a.out);
    let stage = temporary_for(&a.out);
    std::fs::create_dir(&stage).map_err(|e| SimError::Io(a.out.clone(), e))?;
    let result = run_into(&a, &blob, &cfg, &stage, renderer.as_mut());
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&stage);
    }
    result
}

/// Files `run` writes into its output folder.
const RUN_OUTPUTS: &[&str] = &["summary.json", "steps.csv", "plot.png", "video.gif", "video.mp4"];

fn run_into(
    a: &RunArgs,
    blob: &[u8],
    cfg: &RunConfig,
    stage: &Path,
    video: Option<&mut (firmware_sim::video::SceneRenderer, f64)>,
) -> Result<(), SimError> {
    let (summary, rows) = closed_loop::run(blob, cfg).map_err(|e| match (e, &a.model) {
        (SimError::Blob(_, err), Some(p)) => SimError::Blob(p.clone(), err),
        (e, _) => e,
    })?;
    print!("{}", closed_loop::summary_text(&summary));
    let json = serde_json::to_string_pretty(&summary)
        .map_err(|e| SimError::OutputFailed(e.to_string()))?;
    write_atomic(&stage.join("summary.json"), json.as_bytes())?;
    write_atomic(&stage.join("steps.csv"), closed_loop::steps_csv(&rows).as_bytes())?;
    let mut written = vec!["summary.json", "steps.csv"];
    if a.plot {
        firmware_sim::plot::write_run_plot(&stage.join("plot.png"), &summary, &rows)?;
        written.push("plot.png");
    }
    // The renderer, and the plant's control period (seconds per tick).
    if let (Some(v), Some((renderer, dt))) = (a.video(), video) {
        let file = v.format.file_name();
        let r = firmware_sim::video::write_video(
            &stage.join(file),
            renderer,
            cfg.task,
            *dt,
            &summary.video,
            &v,
            summary.model.random_init,
        )?;
        println!(
            "video: episode {}, {} frames of {}x{} ({} of {} ticks{}), {:.1} frames/s rendered, {} KB{}",
            v.episode,
            r.timeline.frames,
            v.size.0,
            v.size.1,
            r.timeline.shown,
            summary.video.len(),
            if r.timeline.speedup > 1.05 {
                format!(", x{:.1} speed", r.timeline.speedup)
            } else {
                String::new()
            },
            r.render_fps,
            r.bytes / 1024,
            if r.ghost_frames > 0 { "" } else { "; no ghost: the blob has no decoder" }
        );
        written.push(file);
    }
    replace_dir(stage, &a.out, RUN_OUTPUTS)?;
    println!("wrote {} in {}", written.join(", "), firmware_sim::printable::path(&a.out));
    if let Some(p) = &a.log_candump {
        let text = firmware_sim::candump::format_log(&summary.bus_log, "can0");
        write_atomic(p, text.as_bytes())?;
        println!("wrote {} ({} frames)", firmware_sim::printable::path(p), summary.bus_log.len());
    }
    if summary.frames.delivered == 0 {
        // A run in which the filter never saw a frame tests nothing: say so, and fail.
        return Err(SimError::NothingDelivered(format!(
            "no observation was delivered in the whole run ({} emitted; the bus is saturated or drops everything); outputs are in {}",
            summary.frames.emitted,
            a.out.display()
        )));
    }
    Ok(())
}

fn run(cli: Cli) -> Result<(), SimError> {
    let command = cli.command.unwrap_or_else(|| Command::Run(RunArgs::parse_from_defaults()));
    match command {
        Command::Run(a) => run_command(a)?,
        Command::Bus { config, dbc, map, seconds, obs, period_ms, seed, json } => {
            if let Some(p) = &json {
                // The report may not replace the files it reads.
                let config_file = Path::new(config.strip_prefix("can:").unwrap_or(&config));
                let mut inputs: Vec<(&str, &Path)> = vec![("--config file", config_file)];
                if let Some(d) = &dbc {
                    inputs.push(("--dbc file", d));
                }
                if let Some(m) = &map {
                    inputs.push(("--map file", m));
                }
                firmware_sim::atomic::check_not_an_input(p, "--json", &inputs)?;
                check_writable(p)?;
            }
            // `--obs 0`: no observation on the bus, only the other messages (a message set
            // analysed on its own).
            if !PERIOD_MS.contains(&period_ms) || !(0..=64).contains(&obs) {
                return Err(SimError::BadOption(
                    "--period-ms must be in 0.1..=10000 and --obs in 0..=64".into(),
                ));
            }
            use firmware_sim::can::dbc::DbcNetwork;
            use firmware_sim::can::preset::{self, CanSpec, PresetError};
            // A DBC without a mapping file (none named, none beside it) is analysed as a
            // message set: its periodic messages, no observation.
            let missing_map = match (&dbc, &map) {
                (Some(d), None) => Some(DbcNetwork::default_map(d)).filter(|m| !m.exists()),
                _ => None,
            };
            let network = match &dbc {
                Some(d) if missing_map.is_some() => {
                    CanSpec::Dbc(Box::new(DbcNetwork::load_message_set(d)?))
                }
                Some(d) => CanSpec::Dbc(Box::new(DbcNetwork::load(d, map.as_deref())?)),
                // `--config` is what follows `can:` in a delay spec; the prefix is optional.
                None => preset::parse(config.strip_prefix("can:").unwrap_or(&config)).map_err(
                    |e| match e {
                        PresetError::Input(e) => e,
                        why => SimError::BadOption(format!(
                            "--config `{config}`: {why}; a bus is a preset RATE[:opt...], a bus TOML file or a DBC network (see --help)"
                        )),
                    },
                )?,
            };
            let obs = match &missing_map {
                Some(m) => {
                    println!(
                        "no mapping file ({} does not exist): the DBC's message set alone, no observation",
                        m.display()
                    );
                    0
                }
                None => obs,
            };
            let cfg = match network {
                CanSpec::Bus(c) => *c,
                CanSpec::Dbc(net) => net.bus_config(obs, period_ms * 1e-3)?,
            };
            if !(seconds > 0.0 && seconds <= MAX_BUS_SECONDS) {
                return Err(SimError::BadOption(format!(
                    "--seconds {seconds} must be in (0, {MAX_BUS_SECONDS}] (an hour of bus time)"
                )));
            }

            let report = bus_report::analyse(cfg, seconds, obs, period_ms * 1e-3, seed)?;
            print!("{}", bus_report::report_text(&report));
            if let Some(p) = json {
                let text = serde_json::to_string_pretty(&report)
                    .map_err(|e| SimError::OutputFailed(e.to_string()))?;
                write_atomic(&p, text.as_bytes())?;
                println!("wrote {}", firmware_sim::printable::path(&p));
            }
        }
        Command::Replay {
            model,
            log,
            out,
            obs,
            act,
            seed,
            step_budget,
            candump,
            dbc,
            map,
            emission,
            period_ms,
            t0,
            interface,
            max_delay,
            max_ticks,
        } => {
            let step_budget = check_budget(step_budget)?;
            // The output replaces a regular file only, and never one of the inputs.
            firmware_sim::atomic::check_replaceable(&out)?;
            firmware_sim::run_files::check_not_a_run_file(&out, "--out")?;
            let named: [(&str, &Option<PathBuf>); 5] = [
                ("--model", &model),
                ("--log", &log),
                ("--candump log", &candump),
                ("--dbc", &dbc),
                ("--map", &map),
            ];
            let inputs: Vec<(&str, &Path)> =
                named.iter().filter_map(|(n, p)| p.as_deref().map(|p| (*n, p))).collect();
            firmware_sim::atomic::check_not_an_input(&out, "--out", &inputs)?;
            let blob = match &model {
                Some(p) => models::read_blob_file(p)?,
                None => models::default_blob(obs, act),
            };
            let window = max_delay.unwrap_or(replay::REPLAY_D);
            if !models::SUPPORTED_D.contains(&window) {
                return Err(SimError::BadOption(format!(
                    "--max-delay {window}: the replay filter is compiled for D in {:?}",
                    models::SUPPORTED_D
                )));
            }
            let n = match (&candump, &log) {
                (Some(path), _) => {
                    if !PERIOD_MS.contains(&period_ms) {
                        return Err(SimError::BadOption(
                            "--period-ms must be in 0.1..=10000".into(),
                        ));
                    }
                    let dbc = dbc.as_deref().expect("clap requires --dbc with --candump");
                    let net = firmware_sim::can::dbc::DbcNetwork::load(dbc, map.as_deref())?;
                    let obs_len = filter_core::Weights::parse(&blob)
                        .map_err(|e| SimError::Blob(model.clone().unwrap_or_default(), e))?
                        .dims
                        .obs as usize;
                    let mut cfg = firmware_sim::candump::DecodeConfig::for_bus(
                        &net.bus_config(obs_len, period_ms * 1e-3)?,
                        net.map.counter.is_some(),
                        obs_len,
                        period_ms * 1e-3,
                        t0,
                        emission,
                    );
                    cfg.interface = interface.clone();
                    if !(1..=firmware_sim::candump::MAX_REPLAY_TICKS).contains(&max_ticks) {
                        return Err(SimError::BadOption(format!(
                            "--max-ticks {max_ticks}: takes 1 to {}",
                            firmware_sim::candump::MAX_REPLAY_TICKS
                        )));
                    }
                    cfg.max_ticks = max_ticks;
                    let emission = cfg.emission;
                    // A regular file only (a FIFO, directory or device is refused).
                    let file = firmware_sim::inputs::open(path)?;
                    let frames =
                        firmware_sim::candump::frames_of(std::io::BufReader::new(file), path);
                    let decoder = firmware_sim::candump::Decoder::new(
                        frames,
                        cfg,
                        &path.display().to_string(),
                    )?;
                    let summary = decoder.summary();
                    let n =
                        replay::run_decoded(&blob, path, decoder, window, &out, seed, step_budget)?;
                    let summary = summary.get();
                    println!(
                        "{}: {} frames{}, {} of the sensor messages ({} malformed: shorter than the DBC's message or CAN FD on a classic network, not decoded), {} complete observations ({} incomplete); tick 0 at {:.6} s; emission ticks from the {}",
                        path.display(),
                        summary.frames,
                        match &interface {
                            Some(i) => format!(
                                " ({} on other interfaces than {i}, skipped)",
                                summary.other_interface
                            ),
                            None => String::new(),
                        },
                        summary.sensor_frames,
                        summary.malformed,
                        summary.observations,
                        summary.incomplete,
                        summary.t0,
                        match emission {
                            firmware_sim::candump::Emission::Counter => "counter signal",
                            firmware_sim::candump::Emission::Timestamp => "timestamps",
                        }
                    );
                    n
                }
                (None, Some(log)) => {
                    replay::run_ticks_window(&blob, log, window, &out, seed, step_budget)?
                }
                (None, None) => unreachable!("clap requires --log or --candump"),
            };
            println!(
                "wrote {} ({} ticks; {} of {} frames taken by the filter)",
                firmware_sim::printable::path(&out),
                n.ticks,
                n.accepted,
                n.frames
            );
            if n.accepted == 0 {
                // A replay in which the filter took no frame tests nothing: say why, and fail.
                return Err(SimError::NothingDelivered(match &n.first_refusal {
                    Some(why) => format!(
                        "the filter refused every one of the log's {} frames (the first: {why}); is the blob for this network's task?",
                        n.frames
                    ),
                    None => format!(
                        "the log gave the filter no frame in {} ticks (no complete observation)",
                        n.ticks
                    ),
                }));
            }
        }
        Command::Bench { quick, json } => {
            if let Some(p) = &json {
                check_writable(p)?;
            }
            let r = firmware_sim::bench::run(quick)?;
            print!("{}", firmware_sim::bench::text(&r));
            if let Some(p) = json {
                let text = serde_json::to_string_pretty(&r)
                    .map_err(|e| SimError::OutputFailed(e.to_string()))?;
                write_atomic(&p, text.as_bytes())?;
                println!("wrote {}", firmware_sim::printable::path(&p));
            }
        }
        Command::CanTable { dbc, map, task, out } => {
            check_writable(&out)?;
            let plant = firmware_sim::plant::Plant::new(
                firmware_sim::plant::Task::parse(&task)?,
                &firmware_sim::plant::assets_dir()?,
            )?;
            let net = firmware_sim::can::dbc::DbcNetwork::load(&dbc, map.as_deref())?;
            let command = format!(
                "firmware-sim can-table {}{} --task {task}",
                dbc.display(),
                map.as_ref().map_or(String::new(), |m| format!(" --map {}", m.display()))
            );
            let text = firmware_sim::can::table::generate(
                &net,
                plant.obs_dim(),
                plant.act_dim(),
                plant.dt(),
                &command,
            )?;
            firmware_sim::atomic::write_atomic(&out, text.as_bytes())?;
            println!("wrote {}", firmware_sim::printable::path(&out));
        }
        Command::Rollout { task, state, actions, out } => {
            check_writable(&out)?;
            let n = firmware_sim::rollout::run(&task, &state, &actions, &out)?;
            println!("wrote {} ({n} steps)", firmware_sim::printable::path(&out));
        }
    }
    Ok(())
}

trait DefaultArgs {
    fn parse_from_defaults() -> Self;
}

impl DefaultArgs for RunArgs {
    fn parse_from_defaults() -> Self {
        #[derive(Parser)]
        struct Only {
            #[command(flatten)]
            run: RunArgs,
        }
        Only::parse_from(["firmware-sim"]).run
    }
}

/// `--period-ms`'s range (ms), one check for `bus` and `replay --candump`.
const PERIOD_MS: std::ops::RangeInclusive<f64> = 0.1..=10_000.0;

fn main() {
    let cli = Cli::parse();
    // A closed stdout (`| head`) ends the process quietly, as Unix tools do, instead of a
    // panic in println! (Rust ignores SIGPIPE by default).
    // SAFETY: restoring a signal's default disposition, before any other thread exists.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    firmware_sim::error::install_panic_hook("firmware-sim");
    // MuJoCo's compiler prints warnings (e.g. half_cheetah.xml's deprecated `settotalmass`)
    // straight to the console; route them to the `log` crate, which this binary leaves
    // silent. Errors still come back as `Err` from the calls that fail.
    // SAFETY: called once, before any other thread exists or MuJoCo is used.
    unsafe { mujoco_rs::prelude::install_logging_hook() };
    firmware_sim::error::install_error_logger("firmware-sim");
    if let Err(e) = run(cli) {
        // One line, whatever the message quotes from the input (control characters escaped).
        eprintln!("firmware-sim: error: {}", firmware_sim::printable::escaped(&e.to_string()));
        std::process::exit(2);
    }
}
