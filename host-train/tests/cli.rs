//! host-train end to end: quick train -> export -> firmware-sim run on the blob; resume gives
//! the same result as an uninterrupted run; bad input gives one line and exit code 2.

use std::path::Path;
use std::process::{Command, Output};

fn ht(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_host-train")).args(args).current_dir(dir).output().unwrap()
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn quick_train_export_and_run_in_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(&["train", "--quick", "--out", "runs/q", "--seed", "1"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    for f in ["model.blob", "metrics.jsonl", "metrics.csv", "learning-curve.png", "latest"] {
        assert!(dir.path().join("runs/q").join(f).exists(), "{f}");
    }
    // The blob of every periodic evaluation is kept, named by its step; the last is the final one.
    let evaluated = evaluated_blobs(&dir.path().join("runs/q"));
    let csv = std::fs::read_to_string(dir.path().join("runs/q/metrics.csv")).unwrap();
    let eval_steps: Vec<String> = csv
        .lines()
        .skip(1)
        .filter(|l| !l.split(',').nth(4).unwrap().is_empty())
        .map(|l| format!("model-{:07}.blob", l.split(',').next().unwrap().parse::<u64>().unwrap()))
        .collect();
    assert!(eval_steps.len() >= 3, "{csv}");
    assert_eq!(evaluated.iter().map(|e| e.0.clone()).collect::<Vec<_>>(), eval_steps);
    assert_eq!(
        evaluated.last().unwrap().1,
        std::fs::read(dir.path().join("runs/q/model.blob")).unwrap()
    );
    for (name, blob) in &evaluated {
        filter_core::Weights::parse(blob).unwrap_or_else(|e| panic!("{name}: {e}"));
    }
    let o = ht(&["export", "--run", "runs/q", "--out", "exported.blob"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let o = ht(&["inspect", "exported.blob"], dir.path());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("method da") && text.contains("env steps 300") && text.contains("gru.w"),
        "{text}"
    );
    assert!(!text.contains("RANDOM WEIGHTS"));
    // Compare: a curve PNG and a table of each run's evaluations.
    let o = ht(&["compare", "runs/q", "again=runs/q", "--out", "cmp/c.png"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let png = std::fs::read(dir.path().join("cmp/c.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let csv = std::fs::read_to_string(dir.path().join("cmp/c.csv")).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 3, "{csv}");
    assert!(lines[1].starts_with("da,300,") && lines[2].starts_with("again,300,"), "{csv}");
    let o = ht(&["compare", "runs/q", "--until", "100", "--out", "cmp/u.png"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let csv = std::fs::read_to_string(dir.path().join("cmp/u.csv")).unwrap();
    assert!(csv.lines().nth(1).unwrap().starts_with("da,100,"), "{csv}");
    let o = ht(&["compare", "no-such-run"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("no-such-run"), "{}", err(&o));
    // The exported blob runs in firmware-sim's closed loop (filter-core on the device path).
    let blob = std::fs::read(dir.path().join("exported.blob")).unwrap();
    let cfg =
        firmware_sim::closed_loop::RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap();
    let (summary, _) = firmware_sim::closed_loop::run(&blob, &cfg).unwrap();
    assert!(!summary.model.random_init && summary.model.method == "da");
    assert!(summary.mean_return.is_finite());

    // int8: from the run, and from the f32 blob; the two are the same bytes (one
    // quantisation of the same weights), inspect says int8, and the blob runs the loop.
    let o = ht(&["export", "--run", "runs/q", "--weights", "int8", "--out", "q8.blob"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(out.contains("int8 weights, format version 5"), "{out}");
    let o = ht(
        &["export", "--blob", "exported.blob", "--weights", "int8", "--out", "b8.blob"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    let q8 = std::fs::read(dir.path().join("q8.blob")).unwrap();
    assert_eq!(q8, std::fs::read(dir.path().join("b8.blob")).unwrap());
    assert!(q8.len() * 2 < blob.len(), "{} vs {}", q8.len(), blob.len());
    let o = ht(&["inspect", "q8.blob"], dir.path());
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(text.contains("format version 5") && text.contains("int8 weights"), "{text}");
    assert!(text.lines().any(|l| l.starts_with("gru.w") && l.contains("int8")), "{text}");
    assert!(text.lines().any(|l| l.starts_with("gru.ln.g") && l.contains("f32")), "{text}");
    let (summary8, _) = firmware_sim::closed_loop::run(&q8, &cfg).unwrap();
    assert!(summary8.mean_return.is_finite() && summary8.model.method == "da");
    // A blob for flashing: the decoder left out, every device tensor the same bits, the same
    // closed loop (the controller never runs the decoder).
    let o = ht(
        &["export", "--blob", "q8.blob", "--weights", "int8", "--no-decoder", "--out", "d8.blob"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("no decoder"));
    let d8 = std::fs::read(dir.path().join("d8.blob")).unwrap();
    let wd = filter_core::Weights::parse(&d8).unwrap();
    let wq = filter_core::Weights::parse(&q8).unwrap();
    assert!(wq.has_decoder && !wd.has_decoder && d8.len() < q8.len());
    assert_eq!(
        (wd.encoding, wd.provenance, wd.training),
        (wq.encoding, wq.provenance, wq.training)
    );
    assert_eq!(wq.first_changed_device_tensor(&wd), None);
    let o = ht(&["inspect", "d8.blob"], dir.path());
    assert!(String::from_utf8_lossy(&o.stdout).contains("decoder    no"));
    let (summary_d8, _) = firmware_sim::closed_loop::run(&d8, &cfg).unwrap();
    assert_eq!(summary_d8.mean_return.to_bits(), summary8.mean_return.to_bits());
    // Back to f32: the dequantised values, the header kept.
    let o =
        ht(&["export", "--blob", "q8.blob", "--weights", "f32", "--out", "back.blob"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let back = std::fs::read(dir.path().join("back.blob")).unwrap();
    let (w8, wb) =
        (filter_core::Weights::parse(&q8).unwrap(), filter_core::Weights::parse(&back).unwrap());
    assert_eq!(
        (wb.encoding, wb.provenance, wb.training),
        (filter_core::blob::Encoding::F32, w8.provenance, w8.training)
    );
    let gru = filter_core::blob::TensorId::GruW;
    assert!(w8.get(gru).iter().zip(wb.get(gru).iter()).all(|(a, b)| a == b));
    // The output may not be the input; a source is required.
    let o =
        ht(&["export", "--blob", "q8.blob", "--weights", "int8", "--out", "./q8.blob"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("its own input"), "{}", err(&o));
    let o = ht(&["export", "--out", "x.blob"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
}

/// The larger device model (`--model large`) trains, exports as int8 (it fits the device
/// only so), and runs in firmware-sim's closed loop.
#[test]
fn large_model_trains_and_runs_as_int8() {
    let dir = tempfile::tempdir().unwrap();
    let o =
        ht(&["train", "--quick", "--model", "large", "--out", "big", "--steps", "120"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let o = ht(&["export", "--run", "big", "--weights", "int8", "--out", "big8.blob"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let blob = std::fs::read(dir.path().join("big8.blob")).unwrap();
    let w = filter_core::Weights::parse(&blob).unwrap();
    assert_eq!(w.dims, filter_core::Dims::of::<filter_core::LargeModel>());
    assert_eq!(w.encoding, filter_core::blob::Encoding::Int8Rows);
    let cfg =
        firmware_sim::closed_loop::RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap();
    let (summary, _) = firmware_sim::closed_loop::run(&blob, &cfg).unwrap();
    assert!(summary.mean_return.is_finite());
}

/// Every method trains (quick), exports a blob labelled with its method, and that blob runs
/// in firmware-sim's closed loop with the method's own agent.
#[test]
fn every_method_trains_and_runs_on_the_device_path() {
    use firmware_sim::closed_loop::{Agent, RunConfig, run};
    let dir = tempfile::tempdir().unwrap();
    for (method, agent) in [
        ("undelayed", Agent::Belief),
        ("memoryless", Agent::Memoryless),
        ("stack", Agent::Stack),
        ("wait", Agent::Wait),
        ("da-inference", Agent::Belief),
    ] {
        let o = ht(
            &["train", "--quick", "--method", method, "--steps", "120", "--out", method],
            dir.path(),
        );
        assert!(o.status.success(), "{method}: {}", err(&o));
        let blob = std::fs::read(dir.path().join(method).join("model.blob")).unwrap();
        let w = filter_core::Weights::parse(&blob).unwrap();
        assert_eq!(w.provenance.method, method);
        assert_eq!(w.input == filter_core::Input::Stack { window: 11 }, method == "stack");
        let cfg = RunConfig {
            agent,
            time_limit: Some(50),
            ..RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
        };
        let (summary, rows) = run(&blob, &cfg).unwrap();
        assert_eq!((summary.agent, rows.len()), (agent, 50), "{method}");
        assert!(summary.mean_return.is_finite(), "{method}");
        // Each method's metrics record real updates.
        let csv = std::fs::read_to_string(dir.path().join(method).join("metrics.csv")).unwrap();
        let last = csv.lines().last().unwrap();
        assert!(last.starts_with("150,15,"), "{method}: 150 env steps, 15 updates: {last}");
    }
}

#[test]
fn resume_continues_exactly() {
    for method in ["memoryless", "da"] {
        resume_continues_exactly_for(method);
    }
}

fn resume_continues_exactly_for(method: &str) {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(
        &["train", "--quick", "--method", method, "--out", "a", "--seed", "4", "--steps", "200"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    let o = ht(
        &["train", "--quick", "--method", method, "--out", "b", "--seed", "4", "--steps", "100"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    let o = ht(&["train", "--resume", "b", "--steps", "200"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let a = std::fs::read(dir.path().join("a/model.blob")).unwrap();
    let b = std::fs::read(dir.path().join("b/model.blob")).unwrap();
    assert_eq!(a, b, "{method}: an interrupted and resumed run ends with the same weights");
    let (ea, eb) = (evaluated_blobs(&dir.path().join("a")), evaluated_blobs(&dir.path().join("b")));
    assert!(!ea.is_empty());
    assert_eq!(ea, eb, "{method}: the evaluated blobs of an interrupted and resumed run");
}

/// `evaluated/` of a run folder: (file name, bytes), sorted by name.
fn evaluated_blobs(run: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(run.join("evaluated"))
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            (e.file_name().to_string_lossy().into_owned(), std::fs::read(e.path()).unwrap())
        })
        .collect();
    v.sort();
    v
}

#[test]
fn bad_input_is_one_line_and_exit_code_2() {
    let dir = tempfile::tempdir().unwrap();
    for (args, needle) in [
        (vec!["train", "--quick", "--task", "cheetah", "--out", "x"], "unknown task"),
        (vec!["train", "--quick", "--delay", "poisson:1", "--out", "x"], "poisson:1"),
        (
            vec![
                "train",
                "--quick",
                "--method",
                "stack",
                "--max-delay",
                "3",
                "--delay",
                "uniform:0:3",
                "--out",
                "x",
            ],
            "not compiled",
        ),
        (vec!["train", "--quick", "--out", "/proc/no-such-dir/run"], "/proc/no-such-dir/run"),
        (vec!["train", "--resume", "missing-run"], "no checkpoint"),
        (vec!["inspect", "missing.blob"], "missing.blob"),
        // Hardening: out-of-range settings are refused before any work.
        (vec!["train", "--quick", "--threads", "100000", "--out", "x"], "--threads 100000"),
        (vec!["train", "--quick", "--threads", "0", "--out", "x"], "--threads 0"),
        (vec!["train", "--quick", "--batch", "100000", "--out", "x"], "--batch 100000"),
        (vec!["train", "--quick", "--batch", "0", "--out", "x"], "--batch 0"),
        (vec!["train", "--quick", "--seq-len", "1", "--out", "x"], "--seq-len 1"),
        (vec!["train", "--quick", "--seq-len", "200", "--out", "x"], "--seq-len 200"),
        (vec!["train", "--quick", "--train-every", "0", "--out", "x"], "--train-every 0"),
        (vec!["train", "--quick", "--imag-starts", "0", "--out", "x"], "--imag-starts 0"),
        (vec!["train", "--quick", "--train-ratio", "0", "--out", "x"], "--train-ratio 0"),
        (vec!["train", "--quick", "--train-ratio", "65", "--out", "x"], "--train-ratio 65"),
        (vec!["train", "--quick", "--train-ratio", "5", "--out", "x"], "does not divide"),
        (
            vec!["train", "--quick", "--model", "large", "--task", "hopper", "--out", "x"],
            "--model large is compiled",
        ),
        (vec!["train", "--quick", "--eval-every", "0", "--out", "x"], "--eval-every 0"),
        (vec!["train", "--steps", "0", "--out", "x"], "--steps 0"),
        (vec!["train", "--quick", "--step-budget", "2", "--out", "x"], "--step-budget 2 is below"),
        (
            vec!["train", "--quick", "--method", "wait", "--step-budget", "4", "--out", "x"],
            "method wait does not act on the filter's belief",
        ),
        (
            vec!["bench", "--model", "large", "--tape-only", "--step-budget", "4"],
            "needs --imagination belief",
        ),
        (vec!["train", "--quick", "--steps", "800", "--out", "x"], "at most 300"),
        (vec!["inspect", "/dev/zero"], "is a character device, not a regular file"),
        // A regular file past the blob limit (sparse: no disk used) is refused unread.
        (vec!["inspect", "huge.blob"], "larger than 64 MiB"),
    ] {
        let huge = std::fs::File::create(dir.path().join("huge.blob")).unwrap();
        huge.set_len(65 << 20).unwrap();
        let o = ht(&args, dir.path());
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", err(&o));
        let e = err(&o);
        assert_eq!(e.trim_end().lines().count(), 1, "{args:?}: {e}");
        assert!(e.contains(needle), "{args:?}: {e}");
    }
    let o = ht(&["train", "--method", "nonsense"], dir.path());
    assert_eq!(o.status.code(), Some(2));
}

/// The larger model on HalfCheetah with its velocities hidden (8 observations) trains,
/// exports and runs in firmware-sim's closed loop; its stack baseline is not compiled.
#[test]
fn the_larger_model_trains_on_hidden_velocities_and_runs_in_the_simulator() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["train", "--quick", "--model", "large", "--task", "half-cheetah-pos"];
    let o = ht(&[&args[..], &["--out", "run", "--quiet"]].concat(), dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let o = ht(&["inspect", "run/model.blob"], dir.path());
    let text = String::from_utf8_lossy(&o.stdout).to_string();
    assert!(text.contains("obs 8, act 6, deter 256, latents 16x16, hidden 192"), "{text}");
    let o = ht(&[&args[..], &["--method", "stack", "--out", "stack"]].concat(), dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("--model large is compiled"), "{}", err(&o));
    let blob = std::fs::read(dir.path().join("run/model.blob")).unwrap();
    let cfg = firmware_sim::closed_loop::RunConfig {
        time_limit: Some(50),
        ..firmware_sim::closed_loop::RunConfig::new("half-cheetah-pos", "uniform:0:10", 10).unwrap()
    };
    let (summary, _) = firmware_sim::closed_loop::run(&blob, &cfg).unwrap();
    assert!(summary.mean_return.is_finite() && summary.episodes[0].steps == 50);
}

/// `--train-ratio` sets the update interval (replayed steps per environment step) and the
/// metrics record it.
#[test]
fn train_ratio_sets_updates_and_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(
        &["train", "--quick", "--steps", "100", "--train-ratio", "16", "--out", "run", "--quiet"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    let text = std::fs::read_to_string(dir.path().join("run/metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(text.lines().last().unwrap()).unwrap();
    // Quick runs replay 4 x 16 = 64 steps per update: ratio 16 is one update per 4 steps.
    assert_eq!(last["train_ratio"], 16.0);
    let (steps, updates) = (last["env_steps"].as_u64().unwrap(), last["updates"].as_u64().unwrap());
    assert!(updates > 0 && updates <= steps / 4 && updates + 16 >= steps / 4, "{steps} {updates}");
    // The blob's provenance says it too (format version 4: with the learner), and so do
    // `inspect` and the simulator's summary.
    let blob = std::fs::read(dir.path().join("run/model.blob")).unwrap();
    assert_eq!(u16::from_le_bytes([blob[4], blob[5]]), 4);
    let w = filter_core::Weights::parse(&blob).unwrap();
    assert!(w.learner.unwrap().starts_with("legacy: training-only heads 1 x hidden units"));
    let t = w.training.unwrap();
    assert_eq!((t.train_ratio, t.batch, t.seq_len, t.actor_grad), (16.0, 4, 16, "backprop"));
    let o = ht(&["inspect", "run/model.blob"], dir.path());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("train ratio 16 (batch 4 x 16 steps), actor gradient backprop"),
        "{text}"
    );
    assert!(text.contains("learner    legacy: training-only heads 1 x hidden units"), "{text}");
    let cfg = firmware_sim::closed_loop::RunConfig {
        time_limit: Some(20),
        ..firmware_sim::closed_loop::RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap()
    };
    let (summary, _) = firmware_sim::closed_loop::run(&blob, &cfg).unwrap();
    assert_eq!(summary.model.train_ratio, Some(16.0));
    let o = ht(
        &["train", "--quick", "--steps", "50", "--actor-grad", "reinforce", "--out", "r2"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    let blob = std::fs::read(dir.path().join("r2/model.blob")).unwrap();
    let t = filter_core::Weights::parse(&blob).unwrap().training.unwrap();
    // Quick runs: 4 x 16 steps every 10 environment steps.
    assert_eq!((t.train_ratio, t.actor_grad), (6.4, "reinforce"));
}

/// A checkpoint whose weights went NaN is not exported as a blob the device would refuse.
#[test]
fn export_refuses_non_finite_weights() {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(&["train", "--quick", "--out", "r", "--steps", "50"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let latest = std::fs::read_to_string(dir.path().join("r/latest")).unwrap();
    let tensors = dir.path().join("r").join(latest.trim()).join("tensors.bin");
    let mut bytes = std::fs::read(&tensors).unwrap();
    bytes[..4].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(&tensors, bytes).unwrap();
    let o = ht(&["export", "--run", "r", "--out", "nan.blob"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("not finite"), "{}", err(&o));
    assert!(!dir.path().join("nan.blob").exists());
}

#[test]
fn resume_refuses_a_run_with_other_dims() {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(&["train", "--quick", "--out", "r", "--steps", "50"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let latest = std::fs::read_to_string(dir.path().join("r/latest")).unwrap();
    let state_path = dir.path().join("r").join(latest.trim()).join("state.json");
    let mut state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&state_path).unwrap()).unwrap();
    state["dims"][2] = 256.into();
    std::fs::write(&state_path, state.to_string()).unwrap();
    let o = ht(&["train", "--resume", "r"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("dims"), "{}", err(&o));
}

/// A dv3-preset run (two-layer heads, DreamerV3's critic and actor): resumes exactly, writes
/// the diagnostics into metrics.csv, and `compare --metric` plots any of its columns.
#[test]
fn dv3_learner_resumes_exactly_and_logs_its_diagnostics() {
    let dir = tempfile::tempdir().unwrap();
    let run = |out: &str, steps: &str| {
        let args = ["train", "--quick", "--learner", "dv3", "--seed", "3", "--steps", steps];
        let o = ht(&[&args[..], &["--out", out]].concat(), dir.path());
        assert!(o.status.success(), "{}", err(&o));
    };
    run("a", "200");
    run("b", "100");
    let o = ht(&["train", "--resume", "b", "--steps", "200"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let read = |p: &str| std::fs::read(dir.path().join(p)).unwrap();
    assert_eq!(read("a/model.blob"), read("b/model.blob"), "resumed dv3 run differs");
    let blob = read("a/model.blob");
    let learner = filter_core::Weights::parse(&blob).unwrap().learner.unwrap().to_string();
    assert!(
        learner
            .starts_with("dv3: training-only heads 2 x 128 units; critic targets fast, slowreg 1"),
        "{learner}"
    );
    assert_eq!(read("a/metrics.csv"), read("b/metrics.csv"));
    // Not the legacy run under another name.
    let o = ht(&["train", "--quick", "--seed", "3", "--steps", "200", "--out", "l"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    assert_ne!(read("a/metrics.csv"), read("l/metrics.csv"));
    let csv = String::from_utf8(read("a/metrics.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    assert_eq!(header.len(), last.len());
    for col in [
        "wm_grad_norm",
        "actor_grad_norm",
        "critic_grad_norm",
        "actor_entropy",
        "return_scale",
        "adv_mean",
        "adv_std",
        "imag_reward",
        "real_reward",
    ] {
        let i = header.iter().position(|h| *h == col).unwrap_or_else(|| panic!("no {col}"));
        let v: f64 = last[i].parse().unwrap_or_else(|_| panic!("{col}: {}", last[i]));
        assert!(v.is_finite(), "{col} = {v}");
        if col.ends_with("grad_norm") || col == "return_scale" {
            assert!(v > 0.0, "{col} = {v}");
        }
    }
    let o = ht(
        &["compare", "a", "legacy=l", "--metric", "actor_entropy", "--out", "c/e.png"],
        dir.path(),
    );
    assert!(o.status.success(), "{}", err(&o));
    let table = std::fs::read_to_string(dir.path().join("c/e.csv")).unwrap();
    assert!(table.lines().nth(2).unwrap().starts_with("legacy,200,"), "{table}");
    let o = ht(&["compare", "a", "--metric", "no_such_column", "--out", "c/x.png"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("no column `no_such_column`"), "{}", err(&o));
    // The replay critic loss runs in the trainer and is logged.
    let o = ht(&["train", "--quick", "--learner", "dv3-repval", "--out", "rv"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let csv = String::from_utf8(read("rv/metrics.csv")).unwrap();
    let header: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = csv.lines().last().unwrap().split(',').collect();
    let at = header.iter().position(|h| *h == "repval_loss").unwrap();
    assert!(last[at].parse::<f64>().unwrap() > 0.0, "{}", last[at]);
    // Out-of-range head settings are refused before any work.
    let o = ht(&["train", "--quick", "--head-layers", "0", "--out", "z"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("--head-layers 0 is out of range"), "{}", err(&o));
}

/// `bench --starts` out of its range is refused with one line and exit code 2 (0 used to
/// panic with an index out of bounds; 100,000,000 was clamped without a word).
#[test]
fn bench_refuses_start_counts_and_repetitions_out_of_range() {
    let dir = tempfile::tempdir().unwrap();
    for starts in ["0", "1025", "100000000"] {
        let o = ht(&["bench", "--model", "large", "--tape-only", "--starts", starts], dir.path());
        assert_eq!(o.status.code(), Some(2), "--starts {starts}: {}", err(&o));
        let e = err(&o);
        assert!(e.contains(&format!("--starts {starts}")) && e.contains("1 to 1024"), "{e}");
        assert_eq!(e.lines().count(), 1, "{e}");
    }
    // The repetitions too: 0 used to be taken as 1, a billion to run for days.
    for reps in ["0", "1001", "1000000000"] {
        let o = ht(&["bench", "--model", "large", "--tape-only", "--reps", reps], dir.path());
        assert_eq!(o.status.code(), Some(2), "--reps {reps}: {}", err(&o));
        assert!(err(&o).contains(&format!("--reps {reps}: takes 1 to 1000")), "{}", err(&o));
    }
}

/// `bench --products` times the update's matrix products by shape: per row, in the text
/// and the JSON, and the products listed are the update's products (their `2 m n k` per
/// call add up to the row's GFLOP per update).
#[test]
fn bench_products_account_for_the_updates_flop() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["bench", "--reference-only", "--tape-only", "--reps", "1", "--starts", "16"];
    let mut args = args.to_vec();
    args.extend(["--threads", "1", "--products", "--json", "b.json"]);
    let o = ht(&args, dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let text = String::from_utf8_lossy(&o.stdout);
    assert_eq!(text.matches("matrix products of one update").count(), 2, "{text}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("b.json")).unwrap()).unwrap();
    for row in rows.as_array().unwrap() {
        let products = row["products"].as_array().expect("products in the JSON");
        let flop: f64 = products
            .iter()
            .map(|p| {
                let dims: Vec<f64> =
                    p["shape"].as_str().unwrap().split('x').map(|d| d.parse().unwrap()).collect();
                p["calls"].as_f64().unwrap() * 2.0 * dims[0] * dims[1] * dims[2]
            })
            .sum();
        let want = row["gflop_per_update"].as_f64().unwrap() * 1e9;
        assert!((flop - want).abs() <= 1e-9 * want, "{flop} vs {want}");
        assert!(products.iter().all(|p| p["ms"].as_f64().unwrap() >= 0.0));
    }
}

/// `train --resume RUN` takes the run's own settings: an option that would be ignored
/// (`--task`, `--seed`, a learner override) is refused, not ignored.
#[test]
fn resume_refuses_options_it_would_ignore() {
    let dir = tempfile::tempdir().unwrap();
    for extra in [["--task", "hopper"], ["--seed", "3"], ["--batch", "8"], ["--out", "x"]] {
        let mut args = vec!["train", "--resume", "r"];
        args.extend(extra);
        let o = ht(&args, dir.path());
        assert_eq!(o.status.code(), Some(2), "{extra:?}: {}", err(&o));
        let e = err(&o);
        assert!(e.contains("--resume") && e.contains(extra[0]), "{e}");
    }
}

/// A blob `export` refuses is named in the error (it was not).
#[test]
fn export_names_the_blob_it_refuses() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("broken.blob"), b"not a blob at all, too short").unwrap();
    let o = ht(
        &["export", "--blob", "broken.blob", "--weights", "int8", "--out", "x.blob"],
        dir.path(),
    );
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("broken.blob: "), "{}", err(&o));
    assert!(!dir.path().join("x.blob").exists());
}

/// `inspect` prints a blob's free-text provenance with its control characters escaped.
#[test]
fn inspect_escapes_control_characters_of_a_blob() {
    let dir = tempfile::tempdir().unwrap();
    let mut buf = vec![0u8; 1 << 20];
    let dims = filter_core::dims::reference::dims(17, 6);
    let n = filter_core::writer::write_random_blob(&mut buf, dims, 0, false, "c\x1b[2J\nFORGED")
        .unwrap();
    std::fs::write(dir.path().join("e.blob"), &buf[..n]).unwrap();
    let o = ht(&["inspect", "e.blob"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(!out.contains('\x1b') && !out.lines().any(|l| l.starts_with("FORGED")), "{out}");
    assert!(out.contains("c\\u{1b}[2J\\nFORGED"), "{out}");
    // The training record's actor-gradient string and the file's own name too.
    let m = host_train::model::HostModel::random(dims, 0).unwrap();
    let blob = m
        .to_blob(
            filter_core::blob::Provenance {
                task: "half-cheetah",
                delay: "uniform:0:10",
                method: "da",
                seed: 0,
                commit: "c",
                env_steps: 1,
                random_init: false,
            },
            Some(filter_core::blob::Training {
                train_ratio: 1.0,
                batch: 1,
                seq_len: 2,
                actor_grad: "g\x1b[2J\nFORGED",
            }),
        )
        .unwrap();
    let name = "t\x1b[1m.blob";
    std::fs::write(dir.path().join(name), blob).unwrap();
    let o = ht(&["inspect", name], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(!out.contains('\x1b') && !out.lines().any(|l| l.starts_with("FORGED")), "{out}");
    assert!(out.contains("g\\u{1b}[2J\\nFORGED") && out.contains("t\\u{1b}[1m.blob"), "{out}");
}

fn mkfifo(p: &Path) {
    let st = Command::new("mkfifo").arg(p).status().expect("mkfifo (coreutils)");
    assert!(st.success());
}

/// The general rule behind the named cases: no output replaces a file the command read,
/// the implicit ones included (a run's pointer and checkpoints when `export` reads the run,
/// a run's metrics when `compare` reads them), and `train` does not start a new run over a
/// folder that holds one.
#[test]
fn no_output_replaces_an_input_of_the_command() {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(&["train", "--quick", "--out", "r", "--seed", "1"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let r = dir.path().join("r");
    let latest = std::fs::read_to_string(r.join("latest")).unwrap();
    let ck = format!("r/{}/state.json", latest.trim());
    // The pointer is a run file (refused by name, before the run is read); the checkpoint's
    // state is refused as an input the export read.
    for (out, says) in [("r/latest", "is a file of the run"), (ck.as_str(), "command reads")] {
        let before = std::fs::read(dir.path().join(out)).unwrap();
        let o = ht(&["export", "--run", "r", "--out", out], dir.path());
        assert_eq!(o.status.code(), Some(2), "export --out {out}: {}", err(&o));
        assert!(err(&o).contains(says), "{out}: {}", err(&o));
        assert_eq!(std::fs::read(dir.path().join(out)).unwrap(), before, "{out} changed");
    }
    // compare's CSV goes beside --out's PNG: into a run folder as the run's metrics.csv
    // (read by compare --metric and --collect) it is refused, whether compare reads that run
    // or not, before the PNG is drawn (none is left, nor its temporary).
    let o = ht(&["train", "--quick", "--out", "s", "--seed", "2"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let csv = std::fs::read(r.join("metrics.csv")).unwrap();
    for args in [
        vec!["compare", "r", "--metric", "eval_return", "--out", "r/metrics.png"],
        vec!["compare", "s", "--out", "r/metrics.png"],
        vec!["compare", "s", "--out", "r/learning-curve.png"],
    ] {
        let o = ht(&args, dir.path());
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", err(&o));
        assert!(err(&o).contains("is a file of the run in r"), "{args:?}: {}", err(&o));
        assert_eq!(std::fs::read(r.join("metrics.csv")).unwrap(), csv);
        let left: Vec<String> = std::fs::read_dir(&r)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".png") && n != "learning-curve.png")
            .collect();
        assert!(left.is_empty(), "{args:?} left {left:?}");
    }
    // A new name beside the run's files is the user's.
    let o = ht(&["compare", "s", "--out", "r/compare.png"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    assert!(r.join("compare.csv").exists());
    // A plot named .csv would be overwritten by its own table.
    let o = ht(&["compare", "s", "--out", "t.csv"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("name the plot NAME.png"), "{}", err(&o));
    assert!(!dir.path().join("t.csv").exists());
    // Other commands' outputs into a run's files: export over another run's blob,
    // belief-gap's JSON as a run's result.
    let blob_r = std::fs::read(r.join("model.blob")).unwrap();
    let o = ht(&["export", "--run", "s", "--out", "r/model.blob"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("`model.blob` is a file of the run"), "{}", err(&o));
    assert_eq!(std::fs::read(r.join("model.blob")).unwrap(), blob_r);
    let o = ht(&["belief-gap", "--blob", "s/model.blob", "--json", "r/result.json"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("`result.json` is a file of the run"), "{}", err(&o));
    assert!(!r.join("result.json").exists());
    // A new run into a folder holding one: refused, its blob untouched.
    let blob = std::fs::read(r.join("model.blob")).unwrap();
    let o = ht(&["train", "--quick", "--out", "r", "--seed", "2"], dir.path());
    assert_eq!(o.status.code(), Some(2), "train over a run: {}", err(&o));
    assert!(err(&o).contains("holds a run") && err(&o).contains("--resume"), "{}", err(&o));
    assert_eq!(std::fs::read(r.join("model.blob")).unwrap(), blob);
}

/// A default that depends on other options adapts to them (the imagination starts to a
/// batch of 1 x 16 rows); a number the user gives is checked and named; a refused run
/// leaves no folder behind.
#[test]
fn defaults_adapt_and_refusals_leave_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let o = ht(&["train", "--quick", "--batch", "1", "--out", "b1"], dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let o =
        ht(&["train", "--quick", "--batch", "1", "--imag-starts", "32", "--out", "b2"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("--imag-starts 32"), "{}", err(&o));
    assert!(!dir.path().join("b2").exists(), "a refused run made its folder");
    // Refused by the trainer's own checks (the larger model has no Hopper build).
    let o = ht(
        &["train", "--quick", "--task", "hopper", "--model", "large", "--out", "b3"],
        dir.path(),
    );
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(!dir.path().join("b3").exists(), "a refused run made its folder");
    // --resume with fewer steps than trained is refused, not ignored.
    let o = ht(&["train", "--resume", "b1", "--steps", "100"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", err(&o));
    assert!(err(&o).contains("--steps 100 is below the 300"), "{}", err(&o));
}

/// A step budget trains: the belief branch follows the budgeted filter's catch-up, the run
/// records the budget, and its collection and evaluations ran the budgeted filter (another
/// run than the unbudgeted one from the same seed).
#[test]
fn a_step_budget_trains_and_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let args = |budget: Option<&'static str>, out: &'static str| {
        let mut a = vec!["train", "--quick", "--imagination", "belief", "--out", out];
        if let Some(b) = budget {
            a.extend(["--step-budget", b]);
        }
        a
    };
    for (budget, out) in [(Some("3"), "budget"), (None, "plain")] {
        let o = ht(&args(budget, out), dir.path());
        assert!(o.status.success(), "{out}: {}", err(&o));
    }
    let t = host_train::train::Trainer::load(&dir.path().join("budget"), None).unwrap();
    assert_eq!(t.cfg.step_budget, Some(3));
    let plain = host_train::train::Trainer::load(&dir.path().join("plain"), None).unwrap();
    assert_eq!(plain.cfg.step_budget, None);
    let metrics = |run: &str| std::fs::read_to_string(dir.path().join(run).join("metrics.csv"));
    assert_ne!(metrics("budget").unwrap(), metrics("plain").unwrap());
}

/// `diagnose` reads a run's checkpoint and changes nothing: the critic's error by the
/// belief's age (every imagined step in one bucket; a plain run in one row) and, with the
/// belief branch and the backprop actor, the gradient by path (the branch adds to the world's
/// path); the same seed gives the same JSON; bad settings are refused.
#[test]
fn diagnose_tables_the_critic_by_age_and_the_gradient_by_path() {
    let dir = tempfile::tempdir().unwrap();
    for (extra, out) in [(&["--imagination", "belief"][..], "belief"), (&[][..], "plain")] {
        let mut a = vec!["train", "--quick", "--out", out];
        a.extend(extra);
        let o = ht(&a, dir.path());
        assert!(o.status.success(), "{out}: {}", err(&o));
    }
    let ckpt = |run: &str| {
        let latest = std::fs::read_to_string(dir.path().join(run).join("latest")).unwrap();
        let state = dir.path().join(run).join(latest.trim()).join("state.json");
        std::fs::read(state).unwrap()
    };
    let before = ckpt("belief");
    let diag = |run: &str, json: &str| {
        let o = ht(&["diagnose", run, "--batches", "3", "--seed", "4", "--json", json], dir.path());
        assert!(o.status.success(), "{run}: {}", err(&o));
        let text = String::from_utf8(o.stdout).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.path().join(json)).unwrap()).unwrap();
        (text, v)
    };
    let (text, v) = diag("belief", "a.json");
    assert!(text.contains("age-0") && text.contains("cosine(world, belief)"), "{text}");
    let rows = v["critic_by_age"].as_array().unwrap();
    let share: f64 = rows.iter().map(|r| r["weight_share"].as_f64().unwrap()).sum();
    assert!((share - 1.0).abs() < 1e-9, "{share}");
    // The quick run's 32 starts x 5 steps, 3 batches.
    let steps: u64 = rows.iter().map(|r| r["steps"].as_u64().unwrap()).sum();
    assert_eq!(steps, 3 * 32 * 5);
    assert!(rows.iter().all(|r| r["mean_abs_error"].as_f64().unwrap() >= 0.0));
    let g = &v["actor_gradient"];
    let (full, world, belief) =
        (g["full"].as_f64().unwrap(), g["world"].as_f64().unwrap(), g["belief"].as_f64().unwrap());
    assert!(full > 0.0 && world > 0.0 && belief > 0.0, "{g}");
    assert!(full <= world + belief + 1e-9, "the triangle inequality: {g}");
    let c = &v["actor_consistency"];
    for path in ["full", "world", "belief"] {
        let x = c[path].as_f64().unwrap();
        assert!(x > 0.0 && x <= 1.0 + 1e-9, "{path}: {c}");
    }
    assert!((c["noise_level"].as_f64().unwrap() - 1.0 / 3f64.sqrt()).abs() < 1e-12, "{c}");
    assert!(text.contains("consistency") && text.contains("belief "), "{text}");
    let (_, again) = diag("belief", "b.json");
    assert_eq!(v, again, "same seed, same figures");
    assert_eq!(ckpt("belief"), before, "the run is unchanged");
    let (text, v) = diag("plain", "c.json");
    assert!(text.contains("no-branch") && text.contains("no belief branch"), "{text}");
    assert_eq!(v["critic_by_age"].as_array().unwrap().len(), 1);
    assert!(v["actor_gradient"].is_null());
    let c = &v["actor_consistency"];
    assert!(c["full"].as_f64().unwrap() > 0.0 && c["world"].is_null(), "{c}");
    let o = ht(&["diagnose", "belief", "--batches", "0"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("--batches 0: takes 1 to 10000"), "{}", err(&o));
    let o = ht(&["diagnose", "no-such-run"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(err(&o).contains("no-such-run"), "{}", err(&o));
}

/// A FIFO with no writer where host-train reads a file (a plan, a blob, a run's pointer, a
/// compared run's metrics) is refused at once with its path (it used to hang).
#[test]
fn a_fifo_is_refused_where_host_train_reads_a_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    mkfifo(&d.join("plan.toml"));
    mkfifo(&d.join("b.blob"));
    std::fs::create_dir_all(d.join("run")).unwrap();
    mkfifo(&d.join("run/latest"));
    mkfifo(&d.join("run/metrics.jsonl"));
    let cases: [&[&str]; 5] = [
        &["sweep", "plan.toml", "--list"],
        &["export", "--blob", "b.blob", "--out", "x.blob"],
        &["inspect", "b.blob"],
        &["train", "--resume", "run"],
        &["compare", "run", "--out", "c.png"],
    ];
    for args in cases {
        let o = ht(args, d);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", err(&o));
        assert!(err(&o).contains("FIFO"), "{args:?}: {}", err(&o));
    }
    // A run's result.json that is a FIFO, where `--collect` reads it.
    std::fs::write(
        d.join("p.toml"),
        "name = \"p\"\nsteps = 1000\nseeds = [0]\n[[part]]\nname = \"a\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\nmethods = [\"da\"]\n",
    )
    .unwrap();
    let run = d.join("s/runs/half-cheetah.da.uniform-0-10.s0");
    std::fs::create_dir_all(&run).unwrap();
    mkfifo(&run.join("result.json"));
    let o = ht(&["sweep", "p.toml", "--out", "s", "--collect"], d);
    assert_eq!(o.status.code(), Some(2), "--collect: {}", err(&o));
    assert!(err(&o).contains("FIFO"), "--collect: {}", err(&o));
}

/// A damaged checkpoint is refused with the file that is damaged, what in it, and what to do.
#[test]
fn a_damaged_checkpoint_names_its_file() {
    let dir = tempfile::tempdir().unwrap();
    let args = ["train", "--quick", "--method", "memoryless", "--out", "r", "--steps", "100"];
    let o = ht(&args, dir.path());
    assert!(o.status.success(), "{}", err(&o));
    let latest = std::fs::read_to_string(dir.path().join("r/latest")).unwrap();
    let ck = dir.path().join("r").join(latest.trim());
    type Damage = fn(&[u8]) -> Vec<u8>;
    let cases: [(&str, Damage, &str); 3] = [
        ("tensors.bin", |b| b[..b.len() / 2].to_vec(), "truncated"),
        ("state.json", |b| b[..b.len() / 2].to_vec(), "not JSON"),
        ("replay.json", |_| b"{\"episodes\": 3}".to_vec(), "its replay buffer"),
    ];
    for (file, damage, what) in cases {
        let good = std::fs::read(ck.join(file)).unwrap();
        std::fs::write(ck.join(file), damage(&good)).unwrap();
        let o = ht(&["train", "--resume", "r", "--steps", "200"], dir.path());
        assert_eq!(o.status.code(), Some(2), "{file}: {}", err(&o));
        let e = err(&o);
        assert!(e.contains(file) && e.contains(what) && e.contains("damaged checkpoint"), "{e}");
        std::fs::write(ck.join(file), good).unwrap();
    }
    let o = ht(&["train", "--resume", "r", "--steps", "200"], dir.path());
    assert!(o.status.success(), "the repaired checkpoint resumes: {}", err(&o));
}
