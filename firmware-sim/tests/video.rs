//! `run --video`: frames are MuJoCo's own (against the Python package's renderer), the ghost
//! is the filter's belief at the same tick, the video changes nothing of the run, and bad
//! video options are refused before any simulation.

use firmware_sim::closed_loop::{self, RunConfig};
use firmware_sim::plant::{Plant, Task, assets_dir};
use firmware_sim::rng::SimRng;
use firmware_sim::video::{SceneRenderer, VideoTick};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn python() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../.deps/venv/bin/python")
}

fn sim(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_firmware-sim")).args(args).current_dir(dir).output().unwrap()
}

fn shipped_blob() -> Vec<u8> {
    firmware_sim::models::shipped_blob(Task::parse("half-cheetah").unwrap())
        .expect("the shipped HalfCheetah blob")
        .to_vec()
}

/// The reference model's trained blob (`models/`, the default before the larger int8 model).
fn reference_blob() -> Vec<u8> {
    std::fs::read(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/half-cheetah-da-uniform-0-10.blob"),
    )
    .unwrap()
}

/// Mean absolute difference per channel value between our frame and the Python package's
/// on the same model, state, camera and size.
fn difference_to_mujoco_python(task: &str, size: (u32, u32)) -> f64 {
    let task = Task::parse(task).unwrap();
    let assets = assets_dir().unwrap();
    let mut plant = Plant::new(task, &assets).unwrap();
    plant.reset(&mut SimRng::new(3, 0));
    let (mut qpos, _) = plant.state();
    // Off the reset pose, so the joints are visibly bent.
    for (i, q) in qpos.iter_mut().enumerate().skip(1) {
        *q += 0.3 * ((i as f64) * 1.7).sin();
    }
    let mut renderer = SceneRenderer::new(task, &assets, size).unwrap();
    let ours = renderer.render(&qpos, None).unwrap().to_vec();
    assert_eq!(ours.len(), (size.0 * size.1 * 3) as usize);

    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("state.json"), serde_json::json!({ "qpos": qpos }).to_string())
        .unwrap();
    let out = Command::new(python())
        .arg(Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/render_reference.py"))
        .arg(assets.join(task.xml_file()))
        .arg(dir.path().join("state.json"))
        .args([size.0.to_string(), size.1.to_string()])
        .arg(dir.path().join("ref.rgb"))
        .output()
        .expect("python from scripts/setup.sh");
    assert!(out.status.success(), "MuJoCo (Python): {}", String::from_utf8_lossy(&out.stderr));
    let reference = std::fs::read(dir.path().join("ref.rgb")).unwrap();
    assert_eq!(reference.len(), ours.len());
    // The frame is not blank: the body and the floor differ from the sky.
    let distinct: std::collections::BTreeSet<&[u8]> = ours.chunks(3).collect();
    assert!(distinct.len() > 100, "{} colours only", distinct.len());
    let total: u64 = ours.iter().zip(&reference).map(|(a, b)| a.abs_diff(*b) as u64).sum();
    total as f64 / ours.len() as f64
}

#[test]
fn a_frame_equals_mujocos_own_renderer() {
    // The same GL stack (Mesa's EGL, llvmpipe) on both sides: measured 0.0 here. Allow 1
    // level of 255 on average for rasteriser differences between Mesa builds.
    for (task, size) in
        [("half-cheetah", (320, 240)), ("hopper", (160, 120)), ("reacher", (96, 64))]
    {
        let d = difference_to_mujoco_python(task, size);
        println!("{task} {}x{}: mean absolute difference {d:.4} (of 255)", size.0, size.1);
        assert!(d <= 1.0, "{task}: mean absolute pixel difference {d}");
    }
}

/// Mean absolute difference between the ghost's joint positions and the plant's, per tick.
fn ghost_errors(blob: &[u8], delay: &str, ticks: usize) -> (Vec<f64>, Vec<f64>) {
    let cfg = RunConfig {
        time_limit: Some(ticks),
        video_episode: Some(0),
        ..RunConfig::new("half-cheetah", delay, 10).unwrap()
    };
    let (summary, rows) = closed_loop::run(blob, &cfg).unwrap();
    assert_eq!(summary.video.len(), ticks);
    let task = cfg.task;
    let mut ghost = Vec::new();
    let mut decoder = Vec::new();
    for (t, row) in summary.video.iter().zip(&rows) {
        let VideoTick { qpos, belief_obs, .. } = t;
        let obs: Vec<f64> = belief_obs.as_ref().unwrap().iter().map(|v| *v as f64).collect();
        let g = task.positions_from_obs(&obs, qpos).unwrap();
        assert_eq!(g[0], qpos[0], "the root's x comes from the true state");
        let n = (qpos.len() - 1) as f64;
        ghost.push(g.iter().zip(qpos).skip(1).map(|(a, b)| (a - b).abs()).sum::<f64>() / n);
        // The decoder's own error on the observed positions (obs[0..8] = qpos[1..9]), and
        // the recorded tick is the one steps.csv reports.
        decoder.push(obs.iter().zip(&qpos[1..]).map(|(a, b)| (a - b).abs()).sum::<f64>() / n);
        assert!((row.signal_true - qpos[1]).abs() < 1e-12, "tick {}: not the same tick", t.tick);
    }
    (ghost, decoder)
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Mean ghost joint errors (rad) of `blob`: delays off; all frames late, ticks 0-9 (no frame
/// yet) and 10-199. Delays off, the ghost must be the decoded posterior.
fn ghost_drift(blob: &[u8]) -> (f64, f64, f64) {
    // Delays off: every frame arrives at once and the ghost is the decoded posterior.
    let (ghost, decoder) = ghost_errors(blob, "fixed:0", 200);
    for (g, d) in ghost.iter().zip(&decoder) {
        assert!((g - d).abs() < 1e-6, "ghost error {g} is not the decoder's error {d}");
    }
    let on_time = mean(&ghost);
    // All frames late (every one by D = 10 ticks): each tick's belief rests on the prior for
    // its last 10 steps (and on the prior alone before the first frame lands at tick 10).
    let (late, _) = ghost_errors(blob, "fixed:10", 200);
    let (blind, lagged) = (mean(&late[..10]), mean(&late[10..]));
    println!(
        "ghost joint error (rad): on time {on_time:.4}; all late: ticks 0-9 {blind:.4}, 10-199 {lagged:.4}"
    );
    (on_time, blind, lagged)
}

#[test]
fn the_ghost_is_the_belief_and_drifts_when_every_frame_is_late() {
    // The reference model. Measured: 0.0433 on time; 0.413 and 0.115 all late.
    let (on_time, blind, lagged) = ghost_drift(&reference_blob());
    assert!(on_time < 0.1, "delays off: mean joint error {on_time} rad");
    assert!(lagged > 2.0 * on_time, "all late: {lagged} against {on_time} on time");
    assert!(blind > 2.0 * lagged, "with no frame at all: {blind} against {lagged}");
    // The shipped (larger, int8) model. Measured: 0.0304 on time; 0.0988 and 0.0788 all late.
    // Its prior from the reset state is much better than the reference's, so the blind ticks
    // are worse than the lagged ones by less.
    let (on_time, blind, lagged) = ghost_drift(&shipped_blob());
    assert!(on_time < 0.1, "delays off: mean joint error {on_time} rad");
    assert!(lagged > 2.0 * on_time, "all late: {lagged} against {on_time} on time");
    assert!(blind > lagged, "with no frame at all: {blind} against {lagged}");
}

#[test]
fn video_changes_nothing_and_is_deterministic() {
    let dir = tempfile::tempdir().unwrap();
    let base = ["run", "--episodes", "2", "--delay", "uniform:0:10", "--seed", "4", "--quiet"];
    let video =
        ["--video", "--video-episode", "1", "--video-seconds", "2", "--video-size", "96x64"];
    let run = |out: &str, with_video: bool| {
        let mut args: Vec<&str> = base.to_vec();
        args.extend(["--out", out]);
        if with_video {
            args.extend(video);
        }
        let o = sim(&args, dir.path());
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    run("plain", false);
    let said = run("a", true);
    run("b", true);
    assert!(said.contains("video: episode 1, 40 frames of 96x64"), "{said}");
    let read = |p: &str| std::fs::read(dir.path().join(p)).unwrap();
    assert_eq!(read("plain/steps.csv"), read("a/steps.csv"));
    let summary = |p: &str| {
        let mut v: serde_json::Value = serde_json::from_slice(&read(p)).unwrap();
        // Host time per tick is a wall-clock figure, different in any two runs.
        v["compute"].as_object_mut().unwrap().remove("host_ns_per_tick");
        v
    };
    assert_eq!(summary("plain/summary.json"), summary("a/summary.json"));
    let gif = read("a/video.gif");
    assert_eq!(&gif[..6], b"GIF89a");
    assert_eq!(gif, read("b/video.gif"), "same seed, same frames");
    assert!(!dir.path().join("plain/video.gif").exists());
}

#[test]
fn bad_video_options_exit_2_before_simulating() {
    let cases: &[(&[&str], &str)] = &[
        (&["--video", "--video-size", "0x0"], "--video-size 0x0 is out of range"),
        (&["--video", "--video-size", "4000x3000"], "--video-size 4000x3000 is out of range"),
        (&["--video", "--video-size", "99999999999x2"], "not a pixel count"),
        (&["--video", "--video-size", "big"], "not WIDTHxHEIGHT"),
        (&["--video", "--video-format", "webm"], "webm"),
        (
            &["--video", "--video-episode", "3"],
            "--video-episode 3 is out of range: the run has 3 episodes",
        ),
        (&["--video", "--video-fps", "0"], "--video-fps 0"),
        (&["--video", "--video-max-frames", "100000"], "--video-max-frames 100000"),
        (&["--video", "--video-seconds", "nan"], "--video-seconds NaN"),
        (&["--video-size", "64x64"], "--video"),
    ];
    for (extra, needle) in cases {
        let dir = tempfile::tempdir().unwrap();
        let mut args = vec!["run", "--episodes", "3"];
        args.extend(*extra);
        let o = sim(&args, dir.path());
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: `{needle}` not in {err}");
        assert!(
            o.stdout.is_empty(),
            "{args:?}: it simulated: {}",
            String::from_utf8_lossy(&o.stdout)
        );
        assert!(!dir.path().join("sim-out").exists(), "{args:?}");
    }
}

#[test]
fn mp4_names_ffmpeg_when_it_is_missing_and_works_when_it_is_there() {
    let dir = tempfile::tempdir().unwrap();
    // A PATH without ffmpeg.
    let o = Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(["run", "--episodes", "1", "--video", "--video-format", "mp4"])
        .env("PATH", dir.path())
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("needs ffmpeg, which is not on PATH"), "{err}");
    assert!(!dir.path().join("sim-out").exists());
    let has_ffmpeg = std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default())
        .any(|d| d.join("ffmpeg").is_file());
    if has_ffmpeg {
        let o = sim(
            &[
                "run",
                "--episodes",
                "1",
                "--quiet",
                "--video",
                "--video-format",
                "mp4",
                "--video-seconds",
                "1",
                "--video-size",
                "64x48",
            ],
            dir.path(),
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let mp4 = std::fs::read(dir.path().join("sim-out/video.mp4")).unwrap();
        assert_eq!(&mp4[4..8], b"ftyp", "an MP4 file");
    }
}

#[test]
fn positions_from_obs_inverts_every_tasks_observation() {
    for name in Task::all_names() {
        let task = Task::parse(&name).unwrap();
        let mut plant = Plant::new(task, &assets_dir().unwrap()).unwrap();
        plant.reset(&mut SimRng::new(9, 0));
        let (mut qpos, qvel) = plant.state();
        for (i, q) in qpos.iter_mut().enumerate() {
            *q += 0.4 * ((i as f64) * 2.3).cos();
        }
        let obs = plant.set_state(&qpos, &qvel).unwrap();
        // Coordinates the observation does not carry come from the "true" state given.
        let mut hint = qpos.clone();
        let back = task.positions_from_obs(&obs, &qpos).unwrap();
        for (i, (a, b)) in back.iter().zip(&qpos).enumerate() {
            let d = (a - b).rem_euclid(std::f64::consts::TAU);
            assert!(d.min(std::f64::consts::TAU - d) < 1e-9, "{name} qpos[{i}]: {a} for {b}");
        }
        // What the observation does carry does not come from the hint.
        hint.iter_mut().for_each(|q| *q += 1.0);
        let from_hint = task.positions_from_obs(&obs, &hint).unwrap();
        let taken = from_hint.iter().zip(&hint).filter(|(a, b)| a == b).count();
        assert!(taken <= 2, "{name}: {taken} coordinates copied from the hint");
        assert!(task.positions_from_obs(&obs[..1], &qpos).is_none(), "{name}: short observation");
    }
}
