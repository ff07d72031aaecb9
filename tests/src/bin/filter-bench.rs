//! filter-core benchmark: host time per tick against the paper's recompute-from-checkpoint
//! filter measured in the same run, MACs per tick, and on QEMU (Cortex-M4F) instructions per
//! tick, instructions per MAC, flash and RAM; the stack baseline's cost beside the filter's.
//! Prints a table, writes JSON. Figures are measured, never asserted.

use da_tests::cycles::{
    CLOCK_HZ, FLASH_WAIT_PER_INT8_WEIGHT, FLASH_WAIT_PER_WEIGHT, InstructionMix, M7_CLOCK_HZ,
    cycle_range_with, m7_cycle_range,
};
use da_tests::qemu::{
    build_firmware_with, is_m7, lines_with, machine_for, run_firmware_logged, run_firmware_on,
    section_sizes,
};
use filter_core::rng::{Stream, hash};
use filter_core::selftest::{Pattern, ScriptedRun};
use filter_core::{
    ActionMode, DelayFilter, Dims, FilterConfig, FrameStack, Input, Model, ModelDims, Recompute,
    RefModel, Vector, state_bytes,
};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

const HELP: &str = "filter-bench: benchmark filter-core on the reference model (17 obs, 6 act, deter 128, 8x8, hidden 96)

USAGE: filter-bench [--out FILE] [--ticks N] [--repeats N] [--quick] [--no-qemu]

  --out FILE     JSON results (default bench-out/filter-core.json)
  --ticks N      ticks per host measurement (default 300)
  --repeats N    host repeats; the median is reported (default 5)
  --quick        60 ticks, 2 repeats (smoke run)
  --no-qemu      skip the Cortex-M4F measurements (no firmware build, no QEMU)
  -h, --help     this text

Patterns: zero-delay (every frame on time), uniform (delay U{0..D}), worst-case (every frame
exactly D late). Baseline: Recompute::FromCheckpoint, the paper's filter, which recomputes
kappa..t every tick; ratio = baseline time / incremental time. Also the stack baseline
(FrameStack of the last D + 1 frames into a zero-window filter, delays U{0..D}) against the
delay filter's incremental uniform-delay time: time ratio, MACs, RAM and blob size.";

struct Args {
    out: String,
    ticks: u64,
    repeats: usize,
    qemu: bool,
}

fn parse_args() -> Result<Args, String> {
    let mut a =
        Args { out: "bench-out/filter-core.json".into(), ticks: 300, repeats: 5, qemu: true };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        let mut value = |name: &str| it.next().ok_or_else(|| format!("{name} needs a value"));
        match arg.as_str() {
            "-h" | "--help" => {
                println!("{HELP}");
                std::process::exit(0);
            }
            "--out" => a.out = value("--out")?,
            "--ticks" => {
                a.ticks = value("--ticks")?.parse().map_err(|_| "--ticks takes a number")?
            }
            "--repeats" => {
                a.repeats = value("--repeats")?.parse().map_err(|_| "--repeats takes a number")?
            }
            "--quick" => {
                a.ticks = 60;
                a.repeats = 2;
            }
            "--no-qemu" => a.qemu = false,
            other => return Err(format!("unknown option {other} (see --help)")),
        }
    }
    if a.ticks == 0 || a.repeats == 0 {
        return Err("--ticks and --repeats must be positive".into());
    }
    Ok(a)
}

struct HostFigures {
    ns_per_tick: f64,
    steps_per_tick: f64,
    macs_per_tick: f64,
}

fn macs(steps: u64, posterior: u64, ticks: u64) -> f64 {
    macs_of::<RefModel>(steps, posterior, ticks)
}

/// MACs per tick of model `M` for `steps` steps (`posterior` of them posterior) over `ticks`.
fn macs_of<M: ModelDims>(steps: u64, posterior: u64, ticks: u64) -> f64 {
    let post = Model::<M>::step_macs(true, true);
    let prior = Model::<M>::step_macs(false, true);
    (posterior * post + (steps - posterior) * prior + ticks * Model::<M>::actor_macs()) as f64
        / ticks as f64
}

fn host_run<const D: usize>(
    model: &Model<'_, RefModel>,
    pattern: Pattern,
    recompute: Recompute,
    ticks: u64,
    repeats: usize,
) -> HostFigures {
    let mut times = Vec::new();
    let (mut steps, mut posterior) = (0, 0);
    for _ in 0..repeats {
        let config = FilterConfig { seed: 7, recompute, ..FilterConfig::default() };
        let mut run = ScriptedRun::<RefModel, D, 1>::new(model, config, pattern);
        let (mut s, mut p) = (0u64, 0u64);
        let mut elapsed = Duration::ZERO;
        for _ in 0..ticks {
            // The scenario's frames are made outside the timed part.
            let frames = run.frames();
            let start = Instant::now();
            let r = std::hint::black_box(run.run_tick(&frames));
            elapsed += start.elapsed();
            s += r.steps as u64;
            p += r.posterior_steps as u64;
        }
        times.push(elapsed);
        (steps, posterior) = (s, p);
    }
    times.sort();
    let median: Duration = times[times.len() / 2];
    HostFigures {
        ns_per_tick: median.as_nanos() as f64 / ticks as f64,
        steps_per_tick: steps as f64 / ticks as f64,
        macs_per_tick: macs(steps, posterior, ticks),
    }
}

filter_core::model_dims! {
    /// The stack baseline's model for D = 10: 11 slots of 17 + 1.
    struct StackD10 { obs: 11 * 18, act: 6, deter: filter_core::dims::reference::DETER, groups: filter_core::dims::reference::GROUPS, classes: filter_core::dims::reference::CLASSES, hidden: filter_core::dims::reference::HIDDEN }
}
filter_core::model_dims! {
    /// The stack baseline's model for D = 20: 21 slots of 17 + 1.
    struct StackD20 { obs: 21 * 18, act: 6, deter: filter_core::dims::reference::DETER, groups: filter_core::dims::reference::GROUPS, classes: filter_core::dims::reference::CLASSES, hidden: filter_core::dims::reference::HIDDEN }
}

struct StackFigures {
    ns_per_tick: f64,
    macs_per_tick: f64,
    state_bytes: usize,
    blob_bytes: usize,
}

/// The stack baseline on the device path: frames with delays U{0..W-1} into a `FrameStack`,
/// the stack into a zero-window filter, the actor: one posterior step per tick.
fn stack_run<M: ModelDims, const W: usize>(ticks: u64, repeats: usize) -> StackFigures {
    let mut buf = vec![0u8; 2 << 20];
    let input = Input::Stack { window: W as u32 };
    let n = filter_core::writer::write_random_blob_with_input(
        &mut buf,
        Dims::of::<M>(),
        input,
        7,
        false,
        "bench",
    )
    .expect("a stack blob fits 2 MiB");
    let model = Model::<M>::from_blob(&buf[..n]).expect("stack blob loads");
    let frame_len = FrameStack::<M, W>::FRAME_LEN;
    let frame = |tau: u64| -> Vec<f32> {
        (0..frame_len).map(|i| ((tau as f32) * 0.05 + i as f32).sin()).collect()
    };
    let mut times = Vec::new();
    for _ in 0..repeats {
        let mut stack = FrameStack::<M, W>::new();
        let mut filter = DelayFilter::<M, 0, 1>::new(
            &model,
            FilterConfig { seed: 7, ..FilterConfig::default() },
        );
        let start = Instant::now();
        for t in 0..ticks {
            for tau in t.saturating_sub(W as u64 - 1)..=t {
                if tau + hash(3, Stream::User, tau, 0, 0) % W as u64 == t {
                    let _ = stack.receive(tau, &frame(tau));
                }
            }
            let _ = filter.receive(t, stack.stacked().as_slice());
            let action = model.act(&filter.features(), ActionMode::Mean, t);
            let _ = filter.advance(std::hint::black_box(&action).as_slice());
            let _ = stack.advance();
        }
        times.push(start.elapsed());
    }
    times.sort();
    StackFigures {
        ns_per_tick: times[times.len() / 2].as_nanos() as f64 / ticks as f64,
        macs_per_tick: (Model::<M>::step_macs(true, true) + Model::<M>::actor_macs()) as f64,
        state_bytes: std::mem::size_of::<FrameStack<M, W>>()
            + std::mem::size_of::<DelayFilter<'_, M, 0, 1>>(),
        blob_bytes: n,
    }
}

fn main() {
    let args = match parse_args() {
        Ok(a) => a,
        Err(e) => {
            eprintln!("filter-bench: {e}");
            std::process::exit(2);
        }
    };
    let mut buf = vec![0u8; 1 << 20];
    let n =
        filter_core::selftest::write_firmware_blob(&mut buf).expect("reference blob fits 1 MiB");
    let blob = &buf[..n];
    let model = Model::<RefModel>::from_blob(blob).expect("reference blob loads");

    let patterns = [Pattern::ZeroDelay, Pattern::Uniform, Pattern::WorstCase];
    let mut host_rows = Vec::new();
    println!("Host (x86-64, one thread): {} ticks x {} repeats, median", args.ticks, args.repeats);
    println!(
        "{:>3} {:<11} {:>13} {:>13} {:>7} {:>10} {:>10} {:>11}",
        "D",
        "pattern",
        "incr ns/tick",
        "naive ns/tick",
        "ratio",
        "incr st/t",
        "naive st/t",
        "MACs/tick"
    );
    for d in [10usize, 20] {
        for pattern in patterns {
            let (inc, naive) = match d {
                10 => (
                    host_run::<10>(
                        &model,
                        pattern,
                        Recompute::Incremental,
                        args.ticks,
                        args.repeats,
                    ),
                    host_run::<10>(
                        &model,
                        pattern,
                        Recompute::FromCheckpoint,
                        args.ticks,
                        args.repeats,
                    ),
                ),
                _ => (
                    host_run::<20>(
                        &model,
                        pattern,
                        Recompute::Incremental,
                        args.ticks,
                        args.repeats,
                    ),
                    host_run::<20>(
                        &model,
                        pattern,
                        Recompute::FromCheckpoint,
                        args.ticks,
                        args.repeats,
                    ),
                ),
            };
            let ratio = naive.ns_per_tick / inc.ns_per_tick;
            println!(
                "{:>3} {:<11} {:>13.0} {:>13.0} {:>6.2}x {:>10.2} {:>10.2} {:>11.0}",
                d,
                pattern.name(),
                inc.ns_per_tick,
                naive.ns_per_tick,
                ratio,
                inc.steps_per_tick,
                naive.steps_per_tick,
                inc.macs_per_tick
            );
            host_rows.push(json!({
                "d": d, "pattern": pattern.name(),
                "incremental": {"ns_per_tick": inc.ns_per_tick, "steps_per_tick": inc.steps_per_tick, "macs_per_tick": inc.macs_per_tick},
                "from_checkpoint": {"ns_per_tick": naive.ns_per_tick, "steps_per_tick": naive.steps_per_tick, "macs_per_tick": naive.macs_per_tick},
                "time_ratio_from_checkpoint_over_incremental": ratio,
            }));
        }
    }

    // The stack baseline against the delay filter (incremental, uniform delays) measured above.
    println!(
        "\nStack baseline (FrameStack + zero-window filter, uniform delays), against the delay filter"
    );
    println!(
        "{:>3} {:>12} {:>14} {:>7} {:>11} {:>12} {:>12} {:>12}",
        "D", "ns/tick", "filter ns/tick", "ratio", "MACs/tick", "state B", "filter B", "blob B"
    );
    let mut stack_rows = Vec::new();
    for d in [10usize, 20] {
        let st = match d {
            10 => stack_run::<StackD10, 11>(args.ticks, args.repeats),
            _ => stack_run::<StackD20, 21>(args.ticks, args.repeats),
        };
        let da = host_rows
            .iter()
            .find(|r| r["d"] == d && r["pattern"] == Pattern::Uniform.name())
            .map_or(f64::NAN, |r| r["incremental"]["ns_per_tick"].as_f64().unwrap_or(f64::NAN));
        let filter_bytes = if d == 10 {
            state_bytes::<RefModel, 10, 1>()
        } else {
            state_bytes::<RefModel, 20, 1>()
        };
        println!(
            "{:>3} {:>12.0} {:>14.0} {:>6.2}x {:>11.0} {:>12} {:>12} {:>12}",
            d,
            st.ns_per_tick,
            da,
            st.ns_per_tick / da,
            st.macs_per_tick,
            st.state_bytes,
            filter_bytes,
            st.blob_bytes
        );
        stack_rows.push(json!({
            "d": d, "ns_per_tick": st.ns_per_tick, "macs_per_tick": st.macs_per_tick,
            "state_bytes": st.state_bytes, "blob_bytes": st.blob_bytes,
            "delay_filter_uniform_ns_per_tick": da, "time_ratio_stack_over_delay_filter": st.ns_per_tick / da,
        }));
    }

    let mut result = json!({
        "model": {"obs": 17, "act": 6, "deter": 128, "groups": 8, "classes": 8, "hidden": 96,
                  "blob_bytes": n,
                  "macs_posterior_step": Model::<RefModel>::step_macs(true, true),
                  "macs_prior_step": Model::<RefModel>::step_macs(false, true),
                  "macs_actor": Model::<RefModel>::actor_macs()},
        "host": {"ticks": args.ticks, "repeats": args.repeats, "rows": host_rows,
                 "filter_state_bytes_d10": state_bytes::<RefModel, 10, 1>(),
                 "filter_state_bytes_d20": state_bytes::<RefModel, 20, 1>()},
        "stack_baseline": stack_rows,
    });

    if args.qemu {
        match qemu_figures() {
            Ok(v) => result["qemu"] = v,
            Err(e) => {
                eprintln!("filter-bench: QEMU part failed: {e}");
                std::process::exit(1);
            }
        }
    }

    if let Some(dir) = std::path::Path::new(&args.out).parent()
        && !dir.as_os_str().is_empty()
    {
        std::fs::create_dir_all(dir)
            .unwrap_or_else(|e| panic!("cannot create {}: {e}", dir.display()));
    }
    let tmp = format!("{}.tmp", args.out);
    std::fs::write(&tmp, serde_json::to_string_pretty(&result).expect("json"))
        .expect("write results");
    std::fs::rename(&tmp, &args.out).expect("rename results");
    println!("\nwrote {}", args.out);
}

/// HalfCheetah's control period (gymnasium's dt): the deadline a tick must meet.
const CONTROL_PERIOD_MS: f64 = 50.0;

fn symbol_address(elf: &std::path::Path, name: &str) -> Result<u64, String> {
    let out = std::process::Command::new("arm-none-eabi-nm")
        .arg(elf)
        .output()
        .map_err(|e| format!("cannot run arm-none-eabi-nm ({e})"))?;
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| {
            let mut f = l.split_whitespace();
            let addr = f.next()?;
            let _kind = f.next()?;
            (f.next()? == name).then(|| u64::from_str_radix(addr, 16).ok()).flatten()
        })
        .map(|a| a & !1)
        .ok_or(format!("symbol {name} not in the trace firmware"))
}

/// The instruction mix of a traced section of filter ticks (see `da_tests::cycles`): the
/// reference model's f32 ticks (`trace`), or the larger model's int8 ticks (`trace,large`).
fn traced_mix(large: bool) -> Result<(InstructionMix, f64), String> {
    let what = if large { "the large int8 model's" } else { "the reference f32 model's" };
    eprintln!("building the trace firmware and tracing 6 uniform-delay ticks of {what} ...");
    let elf = build_firmware_with(Some(if large { "trace,large" } else { "trace" }))?;
    let log = elf.with_file_name("qemu-trace.log");
    let out = run_firmware_logged(&elf, Some(&log), Duration::from_secs(1200))?;
    let info = lines_with(&out, "TRACE").into_iter().next().ok_or("no TRACE line")?;
    let field =
        |k: &str| info.get(k).and_then(|v| v.parse::<u64>().ok()).ok_or(format!("TRACE {k}"));
    let mix = InstructionMix::from_qemu_log(
        &log,
        symbol_address(&elf, "trace_begin")?,
        symbol_address(&elf, "trace_end")?,
    )?;
    let _ = std::fs::remove_file(&log);
    let per_tick = |s, p, t| {
        if large { macs_of::<filter_core::LargeModel>(s, p, t) } else { macs(s, p, t) }
    };
    let macs = per_tick(field("steps")?, field("posterior_steps")?, field("ticks")?)
        * field("ticks")? as f64;
    Ok((mix, macs))
}

fn print_mix(title: &str, mix: &InstructionMix, macs: f64) {
    println!(
        "\nInstruction mix of 6 traced uniform-delay ticks at D = 10, {title} ({} instructions, {:.2} per MAC):",
        mix.instructions,
        mix.instructions as f64 / macs
    );
    for (class, n) in &mix.counts {
        println!(
            "  {:<22} {:>9} {:>6.1}%",
            format!("{class:?}"),
            n,
            100.0 * *n as f64 / mix.instructions as f64
        );
    }
    let (lo, hi) = mix.cpi();
    println!("  => {lo:.2}-{hi:.2} cycles per instruction, plus flash waits (tests/src/cycles.rs)");
}

fn mix_json(mix: &InstructionMix, macs: f64, wait: (f64, f64)) -> Value {
    let classes: serde_json::Map<String, Value> =
        mix.counts.iter().map(|(c, n)| (format!("{c:?}"), json!(n))).collect();
    let (lo, hi) = mix.cpi();
    json!({"instructions": mix.instructions, "macs": macs, "classes": classes,
           "cycles_per_instruction": [lo, hi], "flash_wait_cycles_per_weight": [wait.0, wait.1],
           "clock_hz": CLOCK_HZ})
}

fn qemu_figures() -> Result<Value, String> {
    let (f32_mix, f32_macs) = traced_mix(false)?;
    let (int8_mix, int8_macs) = traced_mix(true)?;
    print_mix("reference model, f32", &f32_mix, f32_macs);
    print_mix("large model, int8", &int8_mix, int8_macs);
    let mixes = Mixes { f32: &f32_mix, int8: &int8_mix };
    let reference = firmware_figures("reference", "bench", &mixes, macs)?;
    let large =
        firmware_figures("large", "large,bench", &mixes, macs_of::<filter_core::LargeModel>)?;
    let large_m7 = firmware_figures(
        "large (Cortex-M7)",
        "large,bench,m7",
        &mixes,
        macs_of::<filter_core::LargeModel>,
    )?;
    Ok(json!({
        "machine": "qemu-system-arm -M netduinoplus2 (STM32F405, Cortex-M4F), -icount shift=0",
        "note": "instruction counts are measured; cycles are an estimate from the traced instruction mix of the same encoding (f32: the reference model, int8: the large model) and the cost model in tests/src/cycles.rs",
        "instruction_mix_f32": mix_json(&f32_mix, f32_macs, FLASH_WAIT_PER_WEIGHT),
        "instruction_mix_int8": mix_json(&int8_mix, int8_macs, FLASH_WAIT_PER_INT8_WEIGHT),
        "control_period_ms": CONTROL_PERIOD_MS,
        "reference_firmware": reference,
        "large_firmware": large,
        "large_firmware_m7": large_m7,
    }))
}

/// The traced mixes that turn instructions into cycles, by weight encoding.
struct Mixes<'a> {
    f32: &'a InstructionMix,
    int8: &'a InstructionMix,
}

/// Builds the bench firmware with `features`, runs it, and prints and returns its rows
/// (one per RUN line: f32 and int8), its per-part profile, flash and RAM. `macs` gives the
/// model's MACs per tick.
fn firmware_figures(
    label: &str,
    features: &str,
    mixes: &Mixes<'_>,
    macs: fn(u64, u64, u64) -> f64,
) -> Result<Value, String> {
    eprintln!("building the {label} firmware ({features}) ...");
    let elf = build_firmware_with(Some(features))?;
    let m7 = is_m7(Some(features));
    let machine = machine_for(Some(features));
    eprintln!("running it under qemu-system-arm -M {machine} -icount shift=0 ...");
    let out = run_firmware_on(&elf, machine, Duration::from_secs(1800))?;
    // The board's clock and cycle model: the STM32F405 (Cortex-M4F, 168 MHz) or the
    // Cortex-M7 profile (480 MHz, tests/src/cycles.rs: m7_cycle_range).
    let (clock_hz, core) = if m7 {
        (M7_CLOCK_HZ, "Cortex-M7 profile (QEMU mps2-an500; cycles for an STM32H7 at 480 MHz)")
    } else {
        (CLOCK_HZ, "Cortex-M4F (QEMU netduinoplus2; cycles for an STM32F405 at 168 MHz)")
    };
    let ms = |cycles: f64| cycles / clock_hz * 1e3;
    let info = lines_with(&out, "DAFW").into_iter().next().ok_or("no DAFW line")?;
    let num = |m: &std::collections::BTreeMap<String, String>, k: &str| -> Result<f64, String> {
        m.get(k).ok_or(format!("missing {k}"))?.parse::<f64>().map_err(|e| format!("{k}: {e}"))
    };
    let insns_per_count = num(&info, "calib_insns")? / num(&info, "calib_counts")?;
    let stack = lines_with(&out, "STACK").into_iter().next().ok_or("no STACK line")?;
    let stack_used = num(&stack, "used")?;
    let sizes = section_sizes(&elf)?;
    let sec = |n: &str| *sizes.get(n).unwrap_or(&0);
    let flash = sec(".vector_table") + sec(".text") + sec(".rodata") + sec(".data");
    let ram_static = sec(".data") + sec(".bss") + sec(".uninit");

    println!(
        "\n{label} firmware on the {core}, -icount shift=0: {insns_per_count:.3} instructions per SysTick count (calibrated)"
    );
    println!(
        "Per tick (cycles and ms at {:.0} MHz from the mix of the same encoding; control period {CONTROL_PERIOD_MS} ms):",
        clock_hz / 1e6
    );
    println!(
        "{:<7} {:>3} {:<11} {:<15} {:>6} {:>6} {:>11} {:>11} {:>9} {:>9} {:>15} {:>6} {:>7} {:>7}",
        "weights",
        "D",
        "pattern",
        "recompute",
        "budget",
        "ticks",
        "insn/tick",
        "max insn",
        "MACs/tick",
        "insn/MAC",
        "max tick ms",
        "deadl.",
        "mean lag",
        "dropped"
    );
    let mut rows = Vec::new();
    for r in lines_with(&out, "RUN") {
        let ticks = num(&r, "ticks")?;
        let steps = num(&r, "steps")? as u64;
        let post = num(&r, "posterior_steps")? as u64;
        let insn_tick = num(&r, "counts")? * insns_per_count / ticks;
        let max_insn = num(&r, "max_counts")? * insns_per_count;
        let macs_tick = macs(steps, post, ticks as u64);
        let budget = num(&r, "budget")? as u32;
        let weights = r.get("weights").map_or("f32", String::as_str);
        let (mix, wait) = if weights == "int8" {
            (mixes.int8, FLASH_WAIT_PER_INT8_WEIGHT)
        } else {
            (mixes.f32, FLASH_WAIT_PER_WEIGHT)
        };
        // The largest tick's MACs are not counted separately: bound its flash waits by the
        // largest tick's instructions at the mean tick's MACs per instruction.
        let max_macs = max_insn * macs_tick / insn_tick;
        let range = |insn: f64, macs: f64| {
            if m7 {
                m7_cycle_range(mix, insn, macs)
            } else {
                cycle_range_with(mix, insn, macs, wait)
            }
        };
        let (lo, hi) = range(max_insn, max_macs);
        let (mean_lo, mean_hi) = range(insn_tick, macs_tick);
        let meets = if ms(hi) <= CONTROL_PERIOD_MS {
            "yes"
        } else if ms(lo) <= CONTROL_PERIOD_MS {
            "maybe"
        } else {
            "no"
        };
        let mean_lag = num(&r, "lag_sum")? / ticks;
        println!(
            "{:<7} {:>3} {:<11} {:<15} {:>6} {:>6} {:>11.0} {:>11.0} {:>9.0} {:>9.2} {:>7.1}-{:<7.1} {:>6} {:>7.2} {:>7}",
            weights,
            r["d"],
            r["pattern"],
            r["recompute"],
            if budget == 0 { "-".to_string() } else { budget.to_string() },
            ticks,
            insn_tick,
            max_insn,
            macs_tick,
            insn_tick / macs_tick,
            ms(lo),
            ms(hi),
            meets,
            mean_lag,
            r["dropped"]
        );
        rows.push(json!({
            "weights": weights,
            "d": r["d"].parse::<u32>().unwrap_or(0), "pattern": r["pattern"], "recompute": r["recompute"],
            "step_budget": if budget == 0 { Value::Null } else { json!(budget) },
            "ticks": ticks, "steps_per_tick": steps as f64 / ticks, "instructions_per_tick": insn_tick,
            "max_instructions_per_tick": max_insn, "macs_per_tick": macs_tick,
            "instructions_per_mac": insn_tick / macs_tick, "checksum": r["checksum"],
            "mean_tick_cycles": [mean_lo, mean_hi], "max_tick_cycles": [lo, hi],
            "max_tick_ms": [ms(lo), ms(hi)], "clock_hz": clock_hz, "meets_50ms_period": meets,
            "mean_lag_ticks": mean_lag, "max_lag_ticks": num(&r, "max_lag")?,
            "budget_dropped": num(&r, "dropped")?,
        }));
    }
    let mut parts = Vec::new();
    let prof = lines_with(&out, "PROF");
    if !prof.is_empty() {
        println!("Profile of one call of each part (instructions):");
    }
    for p in prof.iter().filter(|p| p["part"] != "sink") {
        let per_call = num(p, "counts")? * insns_per_count / num(p, "calls")?;
        let weights = p.get("weights").map_or("f32", String::as_str);
        println!("  {:<5} {:<16} {:>9.0}", weights, p["part"], per_call);
        parts.push(
            json!({"weights": weights, "part": p["part"], "instructions_per_call": per_call}),
        );
    }
    let load_insns = num(&info, "load_counts")? * insns_per_count;
    println!(
        "flash {flash} B (.text {} + .rodata {} + vectors {}), RAM {} B static + {} B stack high-water; blob load+check {:.0} instructions",
        sec(".text"),
        sec(".rodata"),
        sec(".vector_table"),
        ram_static,
        stack_used,
        load_insns
    );
    Ok(json!({
        "features": features,
        "machine": machine,
        "clock_hz": clock_hz,
        "instructions_per_systick_count": insns_per_count,
        "rows": rows,
        "profile": parts,
        "flash_bytes": flash, "text_bytes": sec(".text"), "rodata_bytes": sec(".rodata"),
        "ram_static_bytes": ram_static, "stack_high_water_bytes": stack_used,
        "ram_total_bytes": ram_static as f64 + stack_used,
        "filter_state_bytes_d10": num(&info, "filter_bytes_d10")?, "filter_state_bytes_d20": num(&info, "filter_bytes_d20")?,
        "blob_load_instructions": load_insns,
    }))
}
