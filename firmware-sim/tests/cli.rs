//! The command line: the default run, bus and replay commands, and bad input (one-line error
//! naming the problem, exit code 2, nothing written).

use filter_core::{DelayFilter, FilterConfig, Model};
use firmware_sim::models::{Obs17Act6, default_blob, default_stack_blob};
use std::path::Path;
use std::process::{Command, Output};

fn sim(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_firmware-sim")).args(args).current_dir(dir).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn no_arguments_runs_the_default_model_on_half_cheetah_over_can() {
    let dir = tempfile::tempdir().unwrap();
    let o = sim(&["run", "--episodes", "1", "--plot"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("trained: method da"), "the shipped trained model: {out}");
    assert!(out.contains("half-cheetah") && out.contains("can:125k"), "{out}");
    assert!(out.contains("return") && out.contains("delay") && out.contains("compute"));
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("sim-out/summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(summary["task"], "half-cheetah");
    assert_eq!(summary["model"]["random_init"], false);
    assert_eq!(summary["episodes"].as_array().unwrap().len(), 1);
    let csv = std::fs::read_to_string(dir.path().join("sim-out/steps.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1001, "header + 1000 ticks");
    let png = std::fs::read(dir.path().join("sim-out/plot.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // Truly no arguments: the same defaults (5 episodes).
    let o = sim(&[], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("5 episodes"));
}

#[test]
fn help_explains_every_run_option() {
    let dir = tempfile::tempdir().unwrap();
    let o = sim(&["run", "--help"], dir.path());
    let h = stdout(&o);
    for opt in [
        "--model",
        "--task",
        "--delay",
        "--max-delay",
        "--episodes",
        "--seed",
        "--agent",
        "--out",
        "--plot",
        "--signal",
        "--quiet",
        "--sample-actions",
        "--video",
        "--video-format",
        "--video-episode",
        "--video-size",
        "--video-fps",
        "--video-max-frames",
        "--video-seconds",
    ] {
        assert!(h.contains(opt), "{opt} missing from --help");
    }
}

/// `--sample-actions` runs the policy as the trainer's collection does (a seeded sample of the
/// actor's distribution): other actions than the mean's, the same ones again for the same
/// seed, and said in the summary, so that an evaluation of one cannot pass for the other.
#[test]
fn sampled_actions_differ_from_the_mean_repeat_per_seed_and_are_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let run = |out: &str, sample: bool| {
        let mut args = vec!["run", "--delay", "uniform:0:3", "--episodes", "1", "--seed", "7"];
        args.extend(["--quiet", "--out", out]);
        if sample {
            args.push("--sample-actions");
        }
        let o = sim(&args, dir.path());
        assert!(o.status.success(), "{}", stderr(&o));
        let text = std::fs::read_to_string(dir.path().join(out).join("summary.json")).unwrap();
        let summary: serde_json::Value = serde_json::from_str(&text).unwrap();
        let steps = std::fs::read_to_string(dir.path().join(out).join("steps.csv")).unwrap();
        (stdout(&o), summary, steps)
    };
    let (mean_text, mean, mean_steps) = run("mean", false);
    let (text, sampled, steps) = run("sampled", true);
    let (_, again, steps_again) = run("again", true);
    assert!(text.contains("sampled from the actor"), "{text}");
    assert!(!mean_text.contains("sampled from the actor"), "{mean_text}");
    assert_eq!(sampled["sample_actions"], true);
    assert!(mean.get("sample_actions").is_none(), "mean-action summaries read as before");
    assert_ne!(steps, mean_steps, "sampled actions are not the mean's");
    assert_ne!(sampled["mean_return"], mean["mean_return"]);
    assert_eq!(steps, steps_again, "same seed, same samples");
    assert_eq!(sampled["mean_return"], again["mean_return"]);
}

#[test]
fn every_agent_and_iid_delay_runs() {
    let dir = tempfile::tempdir().unwrap();
    for (agent, delay) in
        [("belief", "uniform:0:10"), ("memoryless", "fixed:3"), ("wait", "gauss:4:2")]
    {
        let o = sim(
            &[
                "run",
                "--task",
                "HalfCheetah-v5",
                "--agent",
                agent,
                "--delay",
                delay,
                "--episodes",
                "1",
                "--quiet",
            ],
            dir.path(),
        );
        assert!(o.status.success(), "{agent}: {}", stderr(&o));
    }
    let o = sim(
        &[
            "run",
            "--task",
            "hopper-pos",
            "--episodes",
            "2",
            "--delay",
            "uniform:0:5",
            "--max-delay",
            "5",
        ],
        dir.path(),
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

/// The stack agent accepts frames by the same window rules as the delay filter: on the same
/// seed and an iid delay (independent of the actions), delivered, late and the delay
/// histogram are equal; the default for a stack blob is the stack agent at its window.
#[test]
fn the_stack_agent_uses_the_frames_the_filter_would() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("stack5.blob"), default_stack_blob(17, 6, 6)).unwrap();
    let summary = |args: &[&str], out: &str| -> serde_json::Value {
        let mut all = vec!["run", "--delay", "gauss:4:2", "--episodes", "1", "--quiet"];
        all.extend_from_slice(args);
        all.extend_from_slice(&["--out", out]);
        let o = sim(&all, dir.path());
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        let text = std::fs::read_to_string(dir.path().join(out).join("summary.json")).unwrap();
        serde_json::from_str(&text).unwrap()
    };
    let stack = summary(&["--model", "stack5.blob"], "stack");
    let belief = summary(&["--max-delay", "5"], "belief");
    assert_eq!(stack["agent"], "stack");
    assert_eq!(stack["max_delay"], 5);
    assert_eq!(stack["model"]["random_init"], true);
    assert_eq!(stack["frames"], belief["frames"]);
    assert_eq!(stack["delay_histogram"], belief["delay_histogram"]);
    assert!(stack["delay_histogram"].as_object().unwrap().len() >= 4, "delays 0..=5 seen");
    assert_eq!(stack["compute"]["steps_per_tick"], 1.0, "one posterior step per tick");
}

fn assert_refused(args: &[&str], needle: &str) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.toml"), "bitrate = \"fast\"\n").unwrap();
    std::fs::write(dir.path().join("corrupt.blob"), b"DAFB not really").unwrap();
    std::fs::write(dir.path().join("hopper.blob"), default_blob(11, 3)).unwrap();
    std::fs::write(dir.path().join("stack5.blob"), default_stack_blob(17, 6, 6)).unwrap();
    std::fs::write(dir.path().join("cheetah.blob"), default_blob(17, 6)).unwrap();
    std::fs::write(dir.path().join("state.json"), "{\"qpos\": [1, 2]").unwrap();
    std::fs::write(dir.path().join("actions.csv"), "0.1,0.2,x\n").unwrap();
    std::fs::write(dir.path().join("log.jsonl"), "{\"tick\": 0, \"frames\": [}\n").unwrap();
    std::fs::write(dir.path().join("good.jsonl"), "{\"tick\": 0, \"frames\": []}\n").unwrap();
    std::fs::write(
        dir.path().join("huge.json"),
        "{\"qpos\": [1e308, 0, 0, 0, 0, 0, 0, 0, 0], \"qvel\": [0, 0, 0, 0, 0, 0, 0, 0, 0]}",
    )
    .unwrap();
    std::fs::write(dir.path().join("zero.csv"), "0,0,0,0,0,0\n").unwrap();
    let bus = |name: &str, text: &str| std::fs::write(dir.path().join(name), text).unwrap();
    bus(
        "dup.toml",
        "[[nodes]]\nname = \"a\"\nid = 0x100\nsignals = 9\n[[nodes]]\nname = \"b\"\nid = 0x101\nsignals = 8\n",
    );
    bus("std-id.toml", "[[nodes]]\nname = \"a\"\nid = 0x800\n");
    bus("period0.toml", "[[nodes]]\nname = \"a\"\nid = 0x100\nperiod_ticks = 0\n");
    bus("signals.toml", "[[nodes]]\nname = \"a\"\nid = 0x100\nsignals = 100\n");
    bus("bg.toml", "background_messages = 10000000\n");
    std::fs::create_dir(dir.path().join("busy")).unwrap();
    std::fs::write(dir.path().join("busy/notes.txt"), "mine").unwrap();
    if let Ok(b) = std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/half-cheetah-da-uniform-0-10.blob"),
    ) {
        std::fs::write(dir.path().join("trained.blob"), b).unwrap();
    }
    let o = sim(args, dir.path());
    assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
    let err = stderr(&o);
    assert_eq!(err.trim_end().lines().count(), 1, "{args:?}: one line: {err}");
    assert!(err.contains(needle), "{args:?}: `{needle}` not in: {err}");
    // Nothing half-written.
    assert!(!dir.path().join("sim-out").exists(), "{args:?}: output written despite the error");
    assert!(!dir.path().join("obs.csv").exists() && !dir.path().join("beliefs.jsonl").exists());
}

#[test]
fn bad_input_gives_one_line_and_exit_code_2() {
    assert_refused(&["run", "--task", "cheetah"], "unknown task `cheetah`");
    assert_refused(&["run", "--delay", "poisson:3"], "poisson:3");
    assert_refused(&["run", "--delay", "uniform:0:30"], "max delay");
    assert_refused(&["run", "--delay", "can:bad.toml"], "bad.toml");
    assert_refused(&["run", "--max-delay", "7", "--delay", "fixed:1"], "not compiled in");
    assert_refused(&["run", "--model", "missing.blob"], "missing.blob");
    assert_refused(&["run", "--model", "corrupt.blob"], "corrupt.blob");
    assert_refused(&["run", "--model", "hopper.blob"], "11 observations");
    // A stack blob runs only with the stack agent, at the window it was trained for, and the
    // stack agent only with a stack blob.
    assert_refused(&["run", "--model", "stack5.blob", "--agent", "belief"], "--agent stack");
    assert_refused(&["run", "--model", "stack5.blob", "--max-delay", "10"], "--max-delay 5");
    assert_refused(&["run", "--model", "cheetah.blob", "--agent", "stack"], "--method stack");
    assert_refused(&["run", "--agent", "stack", "--task", "hopper-pos"], "not compiled");
    assert_refused(&["replay", "--model", "stack5.blob", "--log", "good.jsonl"], "stacked frames");
    assert_refused(
        &["rollout", "--task", "hopper", "--state", "state.json", "--actions", "actions.csv"],
        "state.json",
    );
    assert_refused(&["replay", "--log", "log.jsonl"], "log.jsonl line 1");
    assert_refused(&["run", "--step-budget", "2"], "below the minimum of 3");
    // Hardening: every class of bad input refused up front, one line, exit 2.
    let table: &[(&[&str], &str)] = &[
        (&["run", "--episodes", "0"], "--episodes 0"),
        (&["run", "--model", "/dev/zero"], "is a character device, not a regular file"),
        (&["run", "--out", "busy", "--episodes", "1"], "notes.txt"),
        (&["run", "--delay", "can:125k:load=0.8:load=0.1"], "`load` given twice"),
        (&["run", "--delay", "can:dup.toml"], "both use id 0x101"),
        (&["run", "--delay", "can:std-id.toml"], "extended_ids"),
        (&["run", "--delay", "can:period0.toml"], "period_ticks 0"),
        (&["run", "--delay", "can:signals.toml"], "signals 100"),
        (&["bus", "--config", "bg.toml"], "background_messages 10000000"),
        (&["bus", "--seconds", "inf"], "--seconds inf"),
        (&["bus", "--seconds", "1e9"], "--seconds 1000000000"),
        (&["bus", "--period-ms", "1e-6"], "--period-ms"),
        (&["replay", "--obs", "1771", "--log", "good.jsonl"], "not compiled"),
        (&["replay", "--act", "1178", "--log", "good.jsonl"], "not compiled"),
        (
            &["rollout", "--task", "half-cheetah", "--state", "huge.json", "--actions", "zero.csv"],
            "qpos[0]",
        ),
        (&["bus", "--json", "/proc/no-such-dir/bus.json"], "/proc/no-such-dir/bus.json"),
        // The report does not replace the bus file it reads.
        (&["bus", "--config", "dup.toml", "--json", "./dup.toml"], "is also the --config file"),
        (&["bus", "--config", "can:dup.toml", "--json", "dup.toml"], "is also the --config file"),
        (&["run", "--task", "walker2d", "--episodes", "1"], "no observation was delivered"),
        // A DBC named in capitals is a DBC (the file is missing, not the bit rate unknown),
        // and an empty `map=` says so.
        (&["run", "--delay", "can:NO-SUCH.DBC"], "NO-SUCH.DBC"),
        (&["run", "--delay", "can:net.dbc:map="], "`:map=` names no file"),
    ];
    for (args, needle) in table {
        if args.contains(&"walker2d") {
            // Outputs are written (they show the saturated bus), and the exit status says so.
            let dir = tempfile::tempdir().unwrap();
            let o = sim(args, dir.path());
            assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
            assert!(stderr(&o).contains(needle), "{}", stderr(&o));
            let summary = std::fs::read_to_string(dir.path().join("sim-out/summary.json")).unwrap();
            assert!(summary.contains("no observation of 125 was delivered"), "{summary}");
            continue;
        }
        assert_refused(args, needle);
    }
    if Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../models/half-cheetah-da-uniform-0-10.blob")
        .exists()
    {
        assert_refused(
            &["run", "--model", "trained.blob", "--task", "walker2d", "--delay", "uniform:0:3"],
            "pass --force",
        );
    }
    assert_refused(&["replay", "--log", "good.jsonl", "--step-budget", "0"], "--step-budget 0");
}

#[test]
fn missing_mujoco_files_name_the_fix() {
    let dir = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(["run", "--episodes", "1"])
        .env("DA_MUJOCO_ASSETS", "/nonexistent/assets")
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("scripts/setup.sh"), "{}", stderr(&o));
}

#[test]
fn bus_command_reports_every_message_against_its_bound() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("bus.toml"),
        r#"
bitrate = 250000
background_load = 0.3
[[nodes]]
name = "imu"
id = 0x080
[[nodes]]
name = "joints"
id = 0x200
mailboxes = 2
fifo = true
[[messages]]
name = "engine"
id = 0x010
period_us = 10000
bytes = 8
"#,
    )
    .unwrap();
    let o =
        sim(&["bus", "--config", "bus.toml", "--seconds", "5", "--json", "bus.json"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    for needle in [
        "0x010",
        "0x080",
        "0x200",
        "engine",
        "imu",
        "joints",
        "p99 us",
        "bound us",
        "measured load",
    ] {
        assert!(text.contains(needle), "{needle} missing:\n{text}");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("bus.json")).unwrap())
            .unwrap();
    let load = report["measured_load"].as_f64().unwrap();
    assert!(load > 0.3 && load < 0.9, "{load}");
    // Without errors, the explicit high-priority message never exceeds its analytic bound.
    let engine =
        report["messages"].as_array().unwrap().iter().find(|m| m["node"] == "engine").unwrap();
    assert!(engine["max_us"].as_f64().unwrap() <= engine["bound_us"].as_f64().unwrap());
    // Every message has a deadline (implicit: its period) and a verdict, and the nodes
    // their figures.
    assert_eq!(engine["deadline_us"].as_f64(), Some(10_000.0));
    assert_eq!(engine["schedulable"], true);
    assert_eq!(engine["starved"], false);
    let nodes = report["nodes"].as_array().unwrap();
    let imu = nodes.iter().find(|n| n["name"] == "imu").unwrap();
    assert!(imu["frames_ok"].as_u64().unwrap() > 0, "{imu}");
    assert!(text.contains("deadline us") && text.contains("(jittered) release"), "{text}");

    // A message that hogs the bus starves every lower-priority one: they are still listed,
    // with no frames, marked starved and not schedulable. Its period is its shortest frame
    // at 125 kbit/s (912 us): a shorter one is refused, since it could never be sent.
    std::fs::write(
        dir.path().join("hog.toml"),
        "bitrate = 125000\nbackground_load = 0.0\n[[nodes]]\nname = \"imu\"\nid = 0x080\n[[messages]]\nname = \"hog\"\nid = 0x001\nperiod_us = 912\nbytes = 8\n",
    )
    .unwrap();
    let o =
        sim(&["bus", "--config", "hog.toml", "--seconds", "1", "--json", "hog.json"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("STARVED"), "{}", stdout(&o));
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("hog.json")).unwrap())
            .unwrap();
    let rows = report["messages"].as_array().unwrap();
    let sensor: Vec<_> = rows.iter().filter(|m| m["node"] == "imu").collect();
    assert!(!sensor.is_empty(), "starved messages are listed: {rows:?}");
    for m in sensor {
        assert_eq!(m["frames"], 0);
        assert_eq!(m["starved"], true);
        assert_eq!(m["schedulable"], false);
    }

    // Presets work too.
    let o = sim(&["bus", "--config", "can:500k:load=0.6", "--seconds", "2"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
}

/// A DBC without a mapping file is a message set: `bus --dbc NET.dbc` analyses every
/// periodic message (the sensor ECUs' too, as plain traffic) with no observation and says
/// so; a closed loop over it still needs the mapping and names the file it looked for.
#[test]
fn bus_analyses_a_dbc_without_a_mapping_file() {
    let dir = tempfile::tempdir().unwrap();
    let nets = Path::new(env!("CARGO_MANIFEST_DIR")).join("networks");
    std::fs::copy(nets.join("vehicle.dbc"), dir.path().join("net.dbc")).unwrap();
    let o = sim(&["bus", "--dbc", "net.dbc", "--seconds", "1"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("no mapping file (net.map.toml does not exist)"), "{text}");
    for (id, name) in
        [("0x050", "AirbagStatus"), ("0x130", "RearJoints"), ("0x18ff1001", "ChassisPose")]
    {
        assert!(text.lines().any(|l| l.starts_with(id) && l.contains(name)), "{name}: {text}");
    }
    assert!(text.contains("skipped    DiagRequest"), "{text}");
    assert!(!text.contains("sensor0") && !text.contains("0x100 "), "{text}");
    // With the mapping beside it, the sensor messages carry the observation again.
    std::fs::copy(nets.join("vehicle.map.toml"), dir.path().join("net.map.toml")).unwrap();
    let o = sim(&["bus", "--dbc", "net.dbc", "--seconds", "1"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stdout(&o).contains("no mapping file"), "{}", stdout(&o));
    std::fs::remove_file(dir.path().join("net.map.toml")).unwrap();
    let o = sim(&["run", "--delay", "can:net.dbc", "--episodes", "1"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("net.map.toml"), "{}", stderr(&o));
}

/// `nodes = []` means no sensor nodes: with `--obs 0` the report lists the configured
/// messages only; with an observation to carry it is refused, saying why. Without `nodes`
/// the three default sensor nodes carry it, as before.
#[test]
fn an_explicit_empty_node_list_means_no_sensor_nodes() {
    let dir = tempfile::tempdir().unwrap();
    let msg = "[[messages]]\nname = \"Engine\"\nid = 0x50\nperiod_us = 10000\nbytes = 8\n";
    std::fs::write(dir.path().join("empty.toml"), format!("nodes = []\n{msg}")).unwrap();
    std::fs::write(dir.path().join("default.toml"), msg).unwrap();
    let o = sim(&["bus", "--config", "empty.toml", "--obs", "0", "--seconds", "1"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.lines().any(|l| l.starts_with("0x050") && l.contains("Engine")), "{text}");
    assert!(!text.contains("0x100") && !text.contains("sensor0"), "{text}");
    let o = sim(&["bus", "--config", "empty.toml", "--seconds", "1"], dir.path());
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("`nodes = []` lists no sensor nodes"), "{}", stderr(&o));
    let o = sim(&["bus", "--config", "default.toml", "--seconds", "1"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("0x100") && text.contains("0x050"), "{text}");
}

#[test]
fn replay_matches_the_filter_fed_directly() {
    let dir = tempfile::tempdir().unwrap();
    // A log: tick t receives the frame of t-2 (and of t-1 on odd ticks), one action given.
    let mut log = String::new();
    for t in 0..30u64 {
        let mut frames = Vec::new();
        for tau in [t.wrapping_sub(2), if t % 2 == 1 { t - 1 } else { u64::MAX }] {
            if tau < t + 1 && tau != u64::MAX {
                frames.push(serde_json::json!({"tick": tau, "obs": vec![tau as f32 * 0.1; 17]}));
            }
        }
        let mut line = serde_json::json!({"tick": t, "frames": frames});
        if t == 5 {
            line["action"] = serde_json::json!(vec![0.5f32; 6]);
        }
        log.push_str(&line.to_string());
        log.push('\n');
    }
    std::fs::write(dir.path().join("bus.jsonl"), &log).unwrap();
    // The default blob, and the same weights as int8 (format version 5).
    let f32_blob = default_blob(17, 6);
    let weights = filter_core::Weights::parse(&f32_blob).unwrap();
    let mut int8_blob = vec![0u8; f32_blob.len()];
    let int8 = filter_core::blob::Encoding::Int8Rows;
    let n = filter_core::writer::write_reencoded(&mut int8_blob, &weights, int8, true).unwrap();
    int8_blob.truncate(n);
    std::fs::write(dir.path().join("q8.blob"), &int8_blob).unwrap();
    for (budget, int8) in [(None, false), (Some(3u32), false), (None, true), (Some(3), true)] {
        let out = format!("beliefs-{budget:?}-{int8}.jsonl");
        let mut args = vec!["replay", "--log", "bus.jsonl", "--out", &out];
        if int8 {
            args.extend(["--model", "q8.blob"]);
        }
        let b = budget.map(|b| b.to_string());
        if let Some(b) = &b {
            args.extend(["--step-budget", b]);
        }
        let o = sim(&args, dir.path());
        assert!(o.status.success(), "{}", stderr(&o));
        let lines: Vec<serde_json::Value> = std::fs::read_to_string(dir.path().join(&out))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len(), 30);

        let blob = if int8 { &int8_blob } else { &f32_blob };
        let model = Model::<Obs17Act6>::from_blob(blob).unwrap();
        let config =
            FilterConfig { max_steps_per_tick: budget, surprise: true, ..Default::default() };
        let mut f = DelayFilter::<Obs17Act6, 20, 1>::new(&model, config);
        let mut lagged = false;
        for (t, line) in log.lines().zip(&lines) {
            let entry: serde_json::Value = serde_json::from_str(t).unwrap();
            for fr in entry["frames"].as_array().unwrap() {
                let obs: Vec<f32> = serde_json::from_value(fr["obs"].clone()).unwrap();
                let _ = f.receive(fr["tick"].as_u64().unwrap(), &obs);
            }
            let feat = f.features();
            let got: Vec<f32> = serde_json::from_value(line["features"].clone()).unwrap();
            assert_eq!(got, feat.as_slice().to_vec());
            let action: Vec<f32> = serde_json::from_value(line["action"].clone()).unwrap();
            if entry["tick"] == 5 {
                assert_eq!(action, vec![0.5; 6], "the logged action is applied");
            }
            assert_eq!(line["kappa"].as_u64().unwrap(), f.kappa());
            let (h, want) = (&line["health"], f.health());
            assert_eq!(h["staleness"], want.staleness);
            assert_eq!(h["missing"], want.missing_in_window);
            assert_eq!(h["steps"], want.steps_this_tick);
            assert_eq!(h["lag"], want.lag);
            assert_eq!(h["surprise"].as_f64().map(|v| v as f32), want.surprise);
            lagged |= want.lag > 0;
            f.advance(&action).unwrap();
        }
        // The frames two ticks late need three steps a tick: a budget of 3 keeps up.
        assert!(!lagged, "{budget:?}");
    }
}

#[test]
fn bench_quick_prints_and_writes_figures() {
    let dir = tempfile::tempdir().unwrap();
    let o = sim(&["bench", "--quick", "--json", "bench.json"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("control ticks/s"));
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("bench.json")).unwrap())
            .unwrap();
    for k in ["plant_steps_per_s", "bus_frames_per_s", "closed_loop_ticks_per_s"] {
        assert!(r[k].as_f64().unwrap() > 0.0, "{k}");
    }
}

/// The output folder is replaced as a unit (no file of an earlier run survives beside a new
/// summary), stale stages of a killed run are cleaned, and nobody else's files are touched.
#[test]
fn output_folder_is_replaced_as_a_unit() {
    let dir = tempfile::tempdir().unwrap();
    let o = sim(&["run", "--episodes", "1", "--quiet", "--plot"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(dir.path().join("sim-out/plot.png").exists());
    std::fs::write(dir.path().join(".mine.tmp"), "not ours").unwrap();
    std::fs::create_dir(dir.path().join(".sim-out.1.2.tmp")).unwrap();
    let o = sim(&["run", "--episodes", "1", "--quiet", "--seed", "3"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    // The second run wrote no plot: the first run's plot went with its folder.
    assert!(!dir.path().join("sim-out/plot.png").exists());
    let summary = std::fs::read_to_string(dir.path().join("sim-out/summary.json")).unwrap();
    assert!(summary.contains("\"seed\": 3"), "{summary}");
    assert!(dir.path().join(".mine.tmp").exists(), "another program's temporary is kept");
    assert!(!dir.path().join(".sim-out.1.2.tmp").exists(), "a stale stage is cleaned");
}

/// The default random blob's weights under another provenance (strings a file may carry).
fn blob_with_provenance(task: &str, method: &str, delay: &str, commit: &str) -> Vec<u8> {
    use filter_core::blob::{Provenance, TENSOR_NAMES};
    use filter_core::writer::{TensorSource, write_blob};
    let base = default_blob(17, 6);
    let w = filter_core::Weights::parse(&base).unwrap();
    let tensors: Vec<_> = (0..TENSOR_NAMES.len()).map(|i| w.tensor(i)).collect();
    let values: Vec<Box<dyn Fn(usize) -> f32>> =
        tensors.iter().map(|t| Box::new(move |i| t.get(i)) as Box<dyn Fn(usize) -> f32>).collect();
    let sources: Vec<TensorSource<'_>> = TENSOR_NAMES
        .iter()
        .zip(&tensors)
        .zip(&values)
        .filter(|((_, t), _)| t.rows() > 0)
        .map(|((name, t), v)| TensorSource {
            name,
            rows: t.rows() as u32,
            cols: t.cols() as u32,
            values: v.as_ref(),
        })
        .collect();
    let p = Provenance { task, delay, method, seed: 1, commit, env_steps: 10, random_init: false };
    let mut out = vec![0u8; base.len() + 4096];
    let n = write_blob(&mut out, w.dims, p, &sources).unwrap();
    out.truncate(n);
    out
}

/// A blob's provenance strings with ESC sequences and newlines reach the terminal escaped:
/// `run` prints no control character of theirs and no forged line, and an error quoting
/// them stays one line.
#[test]
fn control_characters_from_a_blob_are_escaped() {
    let dir = tempfile::tempdir().unwrap();
    let evil = blob_with_provenance("half-cheetah", "da\x1b[2J\nFORGED line", "u\x1b]0;t\x07", "c");
    std::fs::write(dir.path().join("evil.blob"), &evil).unwrap();
    let o = sim(&["run", "--model", "evil.blob", "--episodes", "1", "--out", "o"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(!out.contains('\x1b') && !out.contains('\x07'), "{out:?}");
    assert!(!out.lines().any(|l| l.starts_with("FORGED")), "{out}");
    assert!(out.contains("da\\u{1b}[2J\\nFORGED line"), "{out}");
    // A task mismatch quotes the blob's task in the error: one line, escaped.
    let other = blob_with_provenance("hop\x1b[31mper\nX", "da", "none", "c");
    std::fs::write(dir.path().join("other.blob"), &other).unwrap();
    let o = sim(&["run", "--model", "other.blob", "--episodes", "1", "--out", "o2"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let e = stderr(&o);
    assert_eq!(e.lines().count(), 1, "{e:?}");
    assert!(!e.contains('\x1b') && e.contains("hop\\u{1b}[31mper\\nX"), "{e:?}");
}

/// A trained blob's task compares as a task (gymnasium's id is the same task); a trained blob
/// that names no task firmware-sim knows is refused like one of another task, unless --force.
#[test]
fn blob_tasks_compare_as_tasks_and_an_unknown_one_needs_force() {
    let dir = tempfile::tempdir().unwrap();
    for (name, task) in
        [("gym.blob", "HalfCheetah-v5"), ("none.blob", "none"), ("odd.blob", "cheetah")]
    {
        std::fs::write(dir.path().join(name), blob_with_provenance(task, "da", "none", "c"))
            .unwrap();
    }
    let run = |model: &str, extra: &[&str]| {
        let mut args = vec!["run", "--model", model, "--episodes", "1", "--quiet", "--out", "o"];
        args.extend_from_slice(extra);
        sim(&args, dir.path())
    };
    assert!(run("gym.blob", &[]).status.success(), "{}", stderr(&run("gym.blob", &[])));
    for model in ["none.blob", "odd.blob"] {
        let o = run(model, &[]);
        assert_eq!(o.status.code(), Some(2), "{model}: {}", stderr(&o));
        assert!(stderr(&o).contains("names no task firmware-sim knows"), "{}", stderr(&o));
        assert!(run(model, &["--force"]).status.success(), "{model} with --force");
    }
}

/// Output paths reach the terminal escaped: a folder named with ESC, a newline and a
/// right-to-left override gives one "wrote" line without them.
#[test]
fn written_paths_are_printed_escaped() {
    let dir = tempfile::tempdir().unwrap();
    let out = "o\x1b[2J\nFORGED\u{202e}txt";
    let o = sim(&["run", "--episodes", "1", "--delay", "fixed:0", "--out", out], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(!text.contains('\x1b') && !text.contains('\u{202e}'), "{text:?}");
    assert!(!text.lines().any(|l| l.starts_with("FORGED")), "{text}");
    assert!(text.contains("o\\u{1b}[2J\\nFORGED\\u{202e}txt"), "{text}");
}

/// A replay in which the filter takes no frame tests nothing: a log without frames, or one
/// whose every frame a blob of another task refuses, writes its output and exits 2 saying why.
#[test]
fn a_replay_that_fuses_nothing_fails_and_says_why() {
    let dir = tempfile::tempdir().unwrap();
    let log = |frames: bool| {
        (0..20u64)
            .map(|t| {
                let f: Vec<_> = if frames {
                    vec![serde_json::json!({"tick": t, "obs": vec![0.1f32; 17]})]
                } else {
                    vec![]
                };
                serde_json::json!({"tick": t, "frames": f}).to_string() + "\n"
            })
            .collect::<String>()
    };
    std::fs::write(dir.path().join("empty.jsonl"), log(false)).unwrap();
    std::fs::write(dir.path().join("frames.jsonl"), log(true)).unwrap();
    std::fs::write(dir.path().join("hopper.blob"), default_blob(11, 3)).unwrap();
    let o = sim(&["replay", "--log", "empty.jsonl", "--out", "a.jsonl"], dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("no frame in 20 ticks"), "{}", stderr(&o));
    assert!(dir.path().join("a.jsonl").is_file(), "the output is written first");
    let args = ["replay", "--log", "frames.jsonl", "--model", "hopper.blob", "--out", "b.jsonl"];
    let o = sim(&args, dir.path());
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("refused every one of the log's 20 frames"), "{}", stderr(&o));
    let o = sim(&["replay", "--log", "frames.jsonl", "--out", "c.jsonl"], dir.path());
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("20 of 20 frames taken by the filter"), "{}", stdout(&o));
}
