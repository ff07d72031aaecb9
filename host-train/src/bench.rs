//! `host-train bench`: per-update cost split into world-model step, delay-aware beliefs and
//! imagination + actor-critic step, for the reference (device-sized) model and a 256-unit
//! model, on synthetic replay data of the task's shape, plus collection through filter-core.

use crate::engine;
use crate::error::TrainError;
use crate::imagination::ImagMode;
use crate::imagination::{AcState, ImagConfig, update_slow};
use crate::model::{HeadShape, HostModel, HostSampling};
use crate::optim::Adam;
use crate::reference::belief::beliefs;
use crate::reference::learn::{actor_critic, world_loss};
use crate::replay::{BeliefKind, Replay, pick_rows};
use crate::train::ModelSize;
use filter_core::Dims;
use firmware_sim::closed_loop::Episode;
use firmware_sim::rng::SimRng;
use serde::Serialize;
use std::time::Instant;

/// Which implementation of the update is measured.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// candle's autograd ([`crate::reference::learn`], [`crate::reference::belief`]): the baseline and oracle.
    Candle,
    /// The tape engine ([`crate::engine`]) the trainer uses.
    Tape,
}

/// One model's figures (milliseconds per call, medians).
#[derive(Clone, Debug, Serialize)]
pub struct ModelBench {
    /// Label.
    pub model: String,
    /// Implementation.
    pub engine: Engine,
    /// Actor gradient: `reinforce` or `backprop`.
    pub actor_grad: String,
    /// Dimensions.
    pub deter: u32,
    /// Hidden width.
    pub hidden: u32,
    /// Latent groups x classes.
    pub latents: String,
    /// Batch x sequence length.
    pub batch: String,
    /// Imagination starts x horizon.
    pub imagination: String,
    /// World-model step (loss, backward, Adam), ms.
    pub world_model_ms: f64,
    /// Delay-aware beliefs of the imagination starts (what an update rebuilds), ms.
    pub beliefs_ms: f64,
    /// The beliefs ran beside the world model's backward pass (two threads): their time is
    /// inside `world_model_ms` and not added to the total.
    pub beliefs_overlap: bool,
    /// Baseline in the same run: the beliefs of every batch row (16 x 64), ms.
    pub beliefs_all_rows_ms: f64,
    /// The imagined rollout (horizon 15 from every start), ms.
    pub imagination_ms: f64,
    /// Actor and critic losses, backward, Adam (after the rollout), ms.
    pub actor_critic_ms: f64,
    /// The whole update (world model + beliefs + imagination + actor-critic), ms.
    pub total_ms: f64,
    /// Updates per second (1 / total).
    pub updates_per_s: f64,
    /// Matrix-product FLOP of one whole update (world model, beliefs, imagination,
    /// actor-critic; counted `2 m n k` per product; 0 for candle, whose products are not
    /// counted).
    pub gflop_per_update: f64,
    /// `gflop_per_update / total`, GFLOP/s.
    pub gflops: f64,
    /// Processor time of one update, all threads (the all-rows baseline not included), ms.
    /// Time the process waited, or that a virtual machine's host gave to another guest
    /// (steal), is not in it: on a shared machine it is the steadier figure for comparing
    /// two builds.
    pub cpu_ms: f64,
    /// `cpu_ms / total_ms`: how many cores the update kept busy on average.
    pub cores_busy: f64,
    /// With `--products`: the update's matrix products by shape, the costliest first.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub products: Vec<ProductRow>,
}

/// One shape's matrix products in one update (`host-train bench --products`).
#[derive(Clone, Debug, Serialize)]
pub struct ProductRow {
    /// `m x n x k`: `[m x k] * [k x n]`.
    pub shape: String,
    /// How `gemm` reads the operands: `rows` (contiguous along `k` for the left operand,
    /// along `n` for the right one) or `cols`.
    pub layout: String,
    /// Calls per update.
    pub calls: f64,
    /// Milliseconds per update inside `gemm`, summed over threads.
    pub ms: f64,
    /// The rate those calls ran at, GFLOP/s (one thread each).
    pub gflops: f64,
}

fn product_rows(updates: usize) -> Vec<ProductRow> {
    let per = updates.max(1) as f64;
    let read = |by_rows: bool| if by_rows { "rows" } else { "cols" };
    engine::tape::products::take()
        .into_iter()
        .map(|(s, t)| ProductRow {
            shape: format!("{}x{}x{}", s.m, s.n, s.k),
            layout: format!("{}/{}", read(s.lhs_by_rows), read(s.rhs_by_rows)),
            calls: t.calls as f64 / per,
            ms: t.seconds * 1e3 / per,
            gflops: if t.seconds > 0.0 { t.flop / t.seconds / 1e9 } else { 0.0 },
        })
        .collect()
}

/// Processor seconds this process has used so far, all threads (`CLOCK_PROCESS_CPUTIME_ID`).
fn process_cpu_seconds() -> f64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes one timespec through a pointer to a live local.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return 0.0;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn synthetic_replay(dims: Dims, steps: usize, rng: &mut SimRng) -> Replay {
    let mut e = Episode::default();
    for t in 0..steps {
        e.obs.push((0..dims.obs).map(|_| rng.normal() as f32).collect());
        if t + 1 < steps {
            e.actions.push((0..dims.act).map(|_| rng.range(-1.0, 1.0) as f32).collect());
            e.rewards.push(rng.normal());
        }
        e.delays.push(if rng.chance(0.05) { None } else { Some(rng.below(11) as u32) });
    }
    let mut r = Replay::default();
    r.push(&e);
    r
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Benchmarks one model size with one engine and actor-gradient estimator.
#[allow(clippy::too_many_arguments)]
pub fn bench_model(
    label: &str,
    dims: Dims,
    starts: usize,
    reps: usize,
    engine: Engine,
    backprop: bool,
    products: bool,
    mode: ImagMode,
    step_budget: Option<u32>,
) -> candle_core::Result<ModelBench> {
    let mut rng = SimRng::new(0, 0);
    let heads = HeadShape { critic_belief: mode == ImagMode::Belief, ..HeadShape::default() };
    let m = HostModel::random_with_heads(dims, heads, 0)?;
    let replay = synthetic_replay(dims, 4000, &mut rng);
    let group = |pick: &dyn Fn(&str) -> bool| {
        m.names
            .iter()
            .zip(&m.vars)
            .filter(|(n, _)| pick(n))
            .map(|(_, v)| v.clone())
            .collect::<Vec<_>>()
    };
    let mut wm_opt = Adam::new(group(&HostModel::is_world_model), 3e-4, 1000.0)?;
    let mut a_opt = Adam::new(group(&|n: &str| n.starts_with("actor.")), 8e-5, 100.0)?;
    let mut c_opt = Adam::new(group(&|n: &str| n.starts_with("critic.")), 8e-5, 100.0)?;
    let mut ac = AcState { slow: m.critic_params(), range_ema: 0.0 };
    let imag = ImagConfig { starts, backprop, mode, step_budget, ..ImagConfig::default() };
    let threads = crate::engine::tape::threads();
    let kind = if mode == ImagMode::PosteriorStart {
        BeliefKind::Posterior
    } else {
        BeliefKind::Delayed(10)
    };
    let mut overlapped = false;
    let (mut t_wm, mut t_bel, mut t_ac, mut t_all, mut t_imag) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut t_flops, mut t_cpu) = (Vec::new(), Vec::new());
    engine::tape::products::take();
    for rep in 0..reps + 1 {
        // The products of the timed repetitions only (not the warm-up, not the all-rows
        // baseline).
        engine::tape::products::set_recording(products && rep > 0);
        let batch = replay.sample(&mut rng, 16, 64).expect("enough steps");
        let flops0 = engine::tape::flops();
        let cpu0 = process_cpu_seconds();
        let all_rows_cpu;
        let mut all_rows_flops = 0;
        let every: Vec<usize> = (0..batch.b * batch.len).collect();
        let (w, b, all, a, imagine) = match engine {
            Engine::Candle => {
                let s = Instant::now();
                let out = world_loss(&m, &batch, &mut rng)?;
                wm_opt.step(&out.loss.backward()?)?;
                let w = s.elapsed().as_secs_f64();
                let s = Instant::now();
                let rows = pick_rows(batch.b * batch.len, imag.starts, &mut rng);
                let bel = beliefs(&m, &batch, &out.pass(), kind, HostSampling::Sample, &rows)?;
                let b = s.elapsed().as_secs_f64();
                let (s, c) = (Instant::now(), process_cpu_seconds());
                beliefs(&m, &batch, &out.pass(), kind, HostSampling::Sample, &every)?;
                let all = s.elapsed().as_secs_f64();
                all_rows_cpu = process_cpu_seconds() - c;
                let s = Instant::now();
                let o = actor_critic(&m, &bel, &mut ac, &imag, &mut rng)?;
                a_opt.step(&o.actor.backward()?)?;
                c_opt.step(&o.critic.backward()?)?;
                (w, b, all, s.elapsed().as_secs_f64(), o.imagine_secs)
            }
            Engine::Tape => {
                // As the trainer: every loss at the same parameters, then the optimisers.
                let s = Instant::now();
                let params = engine::snapshot(&m)?;
                let sampling = HostSampling::Sample;
                let (out, bel) = if threads > 1 {
                    // The world model's backward pass beside the beliefs (as the trainer).
                    let r = engine::world_step_and_start_rows(
                        &m,
                        &params,
                        &batch,
                        kind,
                        sampling,
                        imag.starts,
                        &mut rng,
                        threads,
                    );
                    (r.0, Some((r.1, r.2, r.3)))
                } else {
                    (engine::world_step(&m, &params, &batch, &mut rng, 1), None)
                };
                let w = s.elapsed().as_secs_f64();
                let (bel, start_rows, b) = match bel {
                    Some((bel, rows, secs)) => {
                        overlapped = true;
                        (bel, rows, secs)
                    }
                    None => {
                        let s = Instant::now();
                        let rows = pick_rows(batch.b * batch.len, imag.starts, &mut rng);
                        let bel = engine::beliefs(&m, &params, &batch, &out, kind, sampling, &rows);
                        (bel, rows, s.elapsed().as_secs_f64())
                    }
                };
                let (s, c) = (Instant::now(), process_cpu_seconds());
                let f = engine::tape::flops();
                engine::tape::products::set_recording(false);
                engine::beliefs(&m, &params, &batch, &out, kind, sampling, &every);
                engine::tape::products::set_recording(products && rep > 0);
                all_rows_flops = engine::tape::flops() - f;
                let all = s.elapsed().as_secs_f64();
                all_rows_cpu = process_cpu_seconds() - c;
                let s = Instant::now();
                // As the trainer: the belief branch starts the world at the posterior.
                let starts =
                    engine::ImagStarts::of(mode, &batch, &start_rows, &out.post, &bel, rep as u64);
                let o = engine::actor_critic_from(
                    &m, &params, &starts, &mut ac, &imag, &mut rng, threads,
                )?;
                let a = s.elapsed().as_secs_f64();
                let s = Instant::now();
                wm_opt.step_flat(&out.grads, &m.vars)?;
                let w = w + s.elapsed().as_secs_f64();
                let s = Instant::now();
                a_opt.step_flat(&o.grads, &m.vars)?;
                c_opt.step_flat(&o.grads, &m.vars)?;
                (w, b, all, a + s.elapsed().as_secs_f64(), o.imagine_secs)
            }
        };
        update_slow(&m, &mut ac)?;
        let cpu = process_cpu_seconds() - cpu0 - all_rows_cpu;
        // The all-rows beliefs are a baseline, not part of the update: their products are
        // counted, so the update's count is taken from a run without them (below).
        let update_flops = engine::tape::flops() - flops0 - all_rows_flops;
        if rep > 0 {
            t_flops.push(update_flops as f64);
            t_cpu.push(cpu);
            // The first repetition warms caches and allocators.
            t_wm.push(w);
            t_bel.push(b);
            t_ac.push(a - imagine);
            t_all.push(all);
            t_imag.push(imagine);
        }
    }
    engine::tape::products::set_recording(false);
    let products = if products { product_rows(reps) } else { Vec::new() };
    let (w, b, a) = (median(t_wm) * 1e3, median(t_bel) * 1e3, median(t_ac) * 1e3);
    let i = median(t_imag) * 1e3;
    let total_ms = w + if overlapped { 0.0 } else { b } + i + a;
    let gflop = median(t_flops) / 1e9;
    let cpu_ms = median(t_cpu) * 1e3;
    Ok(ModelBench {
        model: match (mode, step_budget) {
            (ImagMode::FilterStart, _) => label.to_string(),
            (other, None) => format!("{label} {}", other.name()),
            (other, Some(b)) => format!("{label} {} budget{b}", other.name()),
        },
        engine,
        actor_grad: if backprop { "backprop" } else { "reinforce" }.into(),
        deter: dims.deter,
        hidden: dims.hidden,
        latents: format!("{}x{}", dims.groups, dims.classes),
        batch: "16x64".into(),
        imagination: format!("{starts}x15"),
        world_model_ms: w,
        beliefs_ms: b,
        beliefs_all_rows_ms: median(t_all) * 1e3,
        imagination_ms: i,
        actor_critic_ms: a,
        beliefs_overlap: overlapped,
        total_ms,
        updates_per_s: 1e3 / total_ms,
        gflop_per_update: gflop,
        gflops: gflop / (total_ms / 1e3),
        cpu_ms,
        cores_busy: cpu_ms / total_ms,
        products,
    })
}

/// The reference (device-sized) model.
pub const REFERENCE: Dims = filter_core::dims::reference::dims(17, 6);
/// A 256-unit model (deter 256, 16 x 16 latents, 256 hidden units): the bench's second
/// size, larger than any the device runs, to show how the engine scales (it is not a
/// training option: firmware-sim compiles no closed loop for it).
pub const BIG: Dims = Dims { obs: 17, act: 6, deter: 256, groups: 16, classes: 16, hidden: 256 };

/// The HalfCheetah dims of a `--model` size.
fn size_dims(size: ModelSize) -> Dims {
    match size {
        ModelSize::Reference => REFERENCE,
        ModelSize::Large => firmware_sim::models::LARGE_HALF_CHEETAH,
    }
}

/// What [`run`] measures.
#[derive(Clone, Copy, Debug, Default)]
pub struct BenchOptions {
    /// Repetitions (the median is reported; the first only warms up).
    pub reps: usize,
    /// Skip the 256-unit model.
    pub reference_only: bool,
    /// Skip the candle baseline.
    pub tape_only: bool,
    /// One imagination-start count instead of 256 and 1024.
    pub starts: Option<usize>,
    /// That one size instead, at 256 starts unless `starts` says otherwise.
    pub model: Option<ModelSize>,
    /// Also time the tape's matrix products by shape.
    pub products: bool,
    /// Also time each tape update with this imagination, right after today's.
    pub imagination: Option<ImagMode>,
    /// With `imagination` belief: also time it under this step budget's catch-up lag.
    pub step_budget: Option<u32>,
}

/// The whole benchmark: both sizes at 256 and 1024 imagination starts; per size and count the
/// candle baseline (REINFORCE, as the JAX reference), then the tape engine with REINFORCE and
/// with backpropagation through the dynamics, back to back in one process ([`BenchOptions`]
/// narrows it).
pub fn run(opts: &BenchOptions) -> Result<Vec<ModelBench>, TrainError> {
    let &BenchOptions {
        reps, tape_only, starts, model, products, imagination, step_budget, ..
    } = opts;
    if step_budget.is_some() && imagination != Some(ImagMode::Belief) {
        return Err(TrainError::BadSetting(
            "--step-budget times the belief branch's catch-up lag: it needs --imagination belief"
                .into(),
        ));
    }
    firmware_sim::closed_loop::check_step_budget(step_budget)?;
    if let Some(s) = starts.filter(|s| !(1..=16 * 64).contains(s)) {
        return Err(TrainError::BadSetting(format!(
            "--starts {s} is out of range: it takes 1 to 1024 (the batch's 16 x 64 rows)"
        )));
    }
    let mut rows = Vec::new();
    let one;
    let models: &[(&str, Dims)] = match model {
        Some(size) => {
            one = [(size.name(), size_dims(size))];
            &one
        }
        None if opts.reference_only => &[("reference (device)", REFERENCE)],
        None => &[("reference (device)", REFERENCE), ("256-unit", BIG)],
    };
    for (label, dims) in models {
        let default_counts = if model.is_some() { vec![256] } else { vec![256, 1024] };
        let counts = starts.map_or(default_counts, |s| vec![s]);
        for starts in counts {
            if !tape_only {
                rows.push(bench_model(
                    label,
                    *dims,
                    starts,
                    reps,
                    Engine::Candle,
                    false,
                    false,
                    ImagMode::FilterStart,
                    None,
                )?);
            }
            // With --imagination, each tape row of today's update is followed by the same
            // update with that imagination, and with --step-budget by that imagination under
            // the budget (back to back, one process).
            let modes: Vec<(ImagMode, Option<u32>)> =
                std::iter::once((ImagMode::FilterStart, None))
                    .chain(imagination.map(|m| (m, None)))
                    .chain(imagination.zip(step_budget).map(|(m, b)| (m, Some(b))))
                    .collect();
            for backprop in [false, true] {
                for &(mode, budget) in &modes {
                    rows.push(bench_model(
                        label,
                        *dims,
                        starts,
                        reps,
                        Engine::Tape,
                        backprop,
                        products,
                        mode,
                        budget,
                    )?);
                }
            }
        }
    }
    Ok(rows)
}

/// This machine's peak `f32` FLOP rate, from what the CPU reports at run time.
#[derive(Clone, Debug, Serialize)]
pub struct CpuPeak {
    /// `model name` from /proc/cpuinfo.
    pub cpu: String,
    /// Cores the process may use.
    pub cores: usize,
    /// Widest FMA vector the CPU reports (`avx512f`, `avx2+fma`, or none).
    pub vector: String,
    /// `f32` lanes each FMA pipe retires per cycle: the vector's width, capped by the
    /// microarchitecture's datapath (AMD family 0x19, Zen 3 and Zen 4, runs AVX-512 on
    /// 256-bit pipes, two passes per instruction: 8 lanes; family 0x1A, Zen 5, 16).
    pub lanes: u32,
    /// FMA pipes per core taken (2: AMD Zen 2 to Zen 5 and Intel since Haswell issue two
    /// vector FMAs per cycle; it cannot be read from the CPU).
    pub fma_pipes: u32,
    /// Clock, GHz: the highest `cpu MHz` in /proc/cpuinfo (a VM reports its nominal clock).
    pub ghz: f64,
    /// `cores x fma_pipes x lanes x 2 (multiply and add) x ghz`.
    pub gflops: f64,
}

/// Reads [`CpuPeak`] off this machine.
pub fn cpu_peak() -> CpuPeak {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let field = |name: &str| {
        info.lines()
            .filter(|l| l.starts_with(name))
            .filter_map(|l| l.split_once(':').map(|(_, v)| v.trim().to_string()))
            .collect::<Vec<_>>()
    };
    let cpu = field("model name").into_iter().next().unwrap_or_else(|| "unknown".into());
    let mhz = field("cpu MHz").iter().filter_map(|v| v.parse::<f64>().ok()).fold(0.0, f64::max);
    #[cfg(target_arch = "x86_64")]
    let (vector, lanes) = if std::arch::is_x86_feature_detected!("avx512f") {
        ("avx512f", 16)
    } else if std::arch::is_x86_feature_detected!("avx2")
        && std::arch::is_x86_feature_detected!("fma")
    {
        ("avx2+fma", 8)
    } else {
        ("sse2 (no fma)", 4)
    };
    #[cfg(not(target_arch = "x86_64"))]
    let (vector, lanes) = ("unknown", 4);
    // The datapath: AMD's family number says which Zen it is; Intel parts with AVX-512
    // are taken at full width.
    let amd = field("vendor_id").first().is_some_and(|v| v == "AuthenticAMD");
    let family = field("cpu family").first().and_then(|v| v.parse::<u32>().ok()).unwrap_or(0);
    let datapath_lanes = match (amd, family) {
        (true, 0x17 | 0x19) => 8,
        _ => 16,
    };
    let lanes = lanes.min(datapath_lanes);
    let vector = if amd { format!("{vector}, AMD family {family:#x}") } else { vector.to_string() };
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let ghz = mhz / 1e3;
    let fma_pipes = 2;
    CpuPeak {
        cpu,
        cores,
        vector,
        lanes,
        fma_pipes,
        ghz,
        gflops: cores as f64 * fma_pipes as f64 * lanes as f64 * 2.0 * ghz,
    }
}

/// As a table.
pub fn text(rows: &[ModelBench]) -> String {
    let peak = cpu_peak();
    let mut s = format!(
        "CPU: {} ({} cores, {}: {} f32 lanes per FMA pipe, {} pipes taken, {:.2} GHz): peak {:.0} GFLOP/s = cores x pipes x lanes x 2 x GHz\n",
        peak.cpu, peak.cores, peak.vector, peak.lanes, peak.fma_pipes, peak.ghz, peak.gflops
    );
    s += &format!(
        "{:<20} {:>7} {:>10} {:>9} {:>8} {:>11} {:>11} {:>8} {:>9} {:>8} {:>6} {:>7} {:>9} {:>8} {:>6} {:>20}\n",
        "model",
        "engine",
        "actor grad",
        "imag",
        "wm ms",
        "beliefs ms",
        "imagine ms",
        "ac ms",
        "total ms",
        "cpu ms",
        "cores",
        "upd/s",
        "GFLOP/upd",
        "GFLOP/s",
        "%peak",
        "beliefs all rows ms"
    );
    for r in rows {
        s.push_str(&format!(
            "{:<20} {:>7} {:>10} {:>9} {:>8.1} {:>11} {:>11.1} {:>8.1} {:>9.1} {:>8.1} {:>6.2} {:>7.2} {:>9} {:>8} {:>6} {:>11.1} ({:.1}x)\n",
            r.model,
            match r.engine {
                Engine::Candle => "candle",
                Engine::Tape => "tape",
            },
            r.actor_grad,
            r.imagination,
            r.world_model_ms,
            if r.beliefs_overlap { format!("({:.1})", r.beliefs_ms) } else { format!("{:.1}", r.beliefs_ms) },
            r.imagination_ms,
            r.actor_critic_ms,
            r.total_ms,
            r.cpu_ms,
            r.cores_busy,
            r.updates_per_s,
            if r.gflops > 0.0 { format!("{:.2}", r.gflop_per_update) } else { "-".into() },
            if r.gflops > 0.0 { format!("{:.0}", r.gflops) } else { "-".into() },
            if r.gflops > 0.0 { format!("{:.0}%", 100.0 * r.gflops / peak.gflops) } else { "-".into() },
            r.beliefs_all_rows_ms,
            r.beliefs_all_rows_ms / r.beliefs_ms
        ));
    }
    if rows.iter().any(|r| r.beliefs_overlap) {
        s.push_str("(beliefs in parentheses ran beside the world model's backward pass, on the second thread: inside wm ms, not added to the total)\n");
    }
    s.push_str("(cpu ms: processor time of the update, all threads, without time the process waited or the host gave another guest; cores = cpu ms / total ms)\n");
    for r in rows.iter().filter(|r| !r.products.is_empty()) {
        let total: f64 = r.products.iter().map(|p| p.ms).sum();
        s += &format!(
            "\nmatrix products of one update, {} {} {}: {:.1} ms in gemm (summed over threads), the costliest {} shapes of {}\n",
            r.model,
            r.actor_grad,
            r.imagination,
            total,
            r.products.len().min(PRODUCT_LINES),
            r.products.len()
        );
        s += &format!(
            "{:>16} {:>10} {:>8} {:>9} {:>8} {:>7}\n",
            "m x n x k", "lhs/rhs", "calls", "ms", "GFLOP/s", "share"
        );
        for p in r.products.iter().take(PRODUCT_LINES) {
            s += &format!(
                "{:>16} {:>10} {:>8.1} {:>9.2} {:>8.1} {:>6.1}%\n",
                p.shape,
                p.layout,
                p.calls,
                p.ms,
                p.gflops,
                100.0 * p.ms / total.max(f64::MIN_POSITIVE)
            );
        }
    }
    s
}

/// Shapes printed per row by [`text`] (the JSON has all of them).
const PRODUCT_LINES: usize = 16;
