//! `replay --candump` and `run --log-candump` on a CAN engineer's files: a real `candump -l`
//! log (epoch timestamps) replays without options; every malformed or unbounded input is
//! refused with one line naming it (exit 2), before anything is written; no command writes
//! over its own input or over something that is not a regular file.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

fn sim(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_firmware-sim")).args(args).current_dir(dir).output().unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A one-episode run of the vehicle network with its candump log at `d/bus.log`.
fn logged_run(d: &Path) -> String {
    let net = root().join("firmware-sim/networks/vehicle.dbc");
    let delay = format!("can:{}", net.display());
    let o = sim(
        &["run", "--delay", &delay, "--episodes", "1", "--seed", "2", "--quiet", "--out", "run"]
            .iter()
            .copied()
            .chain(["--log-candump", "bus.log"])
            .collect::<Vec<_>>(),
        d,
    );
    assert!(o.status.success(), "{}", stderr(&o));
    net.display().to_string()
}

fn replay(d: &Path, net: &str, log: &str, out: &str, extra: &[&str]) -> Output {
    let mut args = vec!["replay", "--candump", log, "--dbc", net, "--out", out];
    args.extend_from_slice(extra);
    sim(&args, d)
}

/// `candump -l` writes epoch time: the same log shifted by 1.7e9 s replays, without --t0, to
/// the same beliefs and actions as the simulator's own log.
#[test]
fn a_candump_log_with_epoch_timestamps_replays_without_options() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let net = logged_run(d);
    let text = std::fs::read_to_string(d.join("bus.log")).unwrap();
    let shift = 1_700_000_000.0;
    let epoch: String = text
        .lines()
        .map(|l| {
            let (ts, rest) = l.split_once(' ').unwrap();
            let t: f64 = ts.trim_matches(|c| c == '(' || c == ')').parse().unwrap();
            // As candump writes it: seconds and microseconds, from integers.
            let us = (t * 1e6).round() as u64 + (shift * 1e6) as u64;
            format!("({}.{:06}) {rest}\n", us / 1_000_000, us % 1_000_000)
        })
        .collect();
    std::fs::write(d.join("epoch.log"), epoch).unwrap();
    let a = replay(d, &net, "bus.log", "a.jsonl", &[]);
    assert!(a.status.success(), "{}", stderr(&a));
    let b = replay(d, &net, "epoch.log", "b.jsonl", &[]);
    assert!(b.status.success(), "{}", stderr(&b));
    assert!(String::from_utf8_lossy(&b.stdout).contains("tick 0 at 1700000000.000000 s"));
    let (a, b) = (
        std::fs::read_to_string(d.join("a.jsonl")).unwrap(),
        std::fs::read_to_string(d.join("b.jsonl")).unwrap(),
    );
    assert!(a.lines().count() > 900, "{}", a.lines().count());
    assert_eq!(a, b, "an epoch log replays as the same log from 0");
    // CRLF line endings are a legitimate spelling of the same log.
    let crlf = text.replace('\n', "\r\n");
    std::fs::write(d.join("crlf.log"), crlf).unwrap();
    let c = replay(d, &net, "crlf.log", "c.jsonl", &[]);
    assert!(c.status.success(), "{}", stderr(&c));
    assert_eq!(std::fs::read_to_string(d.join("c.jsonl")).unwrap(), a);
}

/// Each bad input: exit 2, one line naming the problem, no output written, the inputs
/// unchanged.
#[test]
fn bad_candump_inputs_are_refused_with_one_line() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let net = logged_run(d);
    let text = std::fs::read_to_string(d.join("bus.log")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let first = lines[0];
    let (ts, rest) = first.split_once(' ').unwrap();
    let with = |extra: &str| format!("{text}{extra}\n");
    // (case, log text, extra replay options, what the message must contain)
    let cases: Vec<(&str, String, Vec<&str>, &str)> = vec![
        ("huge timestamp", format!("(1e300) {rest}\n{text}"), vec![], "not a timestamp"),
        ("signed timestamp", format!("(-1.000000) {rest}\n"), vec![], "not a timestamp"),
        ("t0 nan", text.clone(), vec!["--t0", "nan"], "--t0 NaN"),
        ("t0 inf", text.clone(), vec!["--t0", "inf"], "--t0 inf"),
        ("t0 negative", text.clone(), vec!["--t0=-1e300"], "--t0 -1e300: the time of tick 0"),
        ("t0 after a frame", text.clone(), vec!["--t0", "1.0"], "is before --t0"),
        ("frame far out", with(&format!("(100000.000000) {rest}")), vec![], "--max-ticks 100000"),
        // The run's 1,000 ticks under a bound of 500: refused at the frame that passes it.
        ("longer than the bound", text.clone(), vec!["--max-ticks", "500"], "--max-ticks 500"),
        ("bound 0", text.clone(), vec!["--max-ticks", "0"], "--max-ticks 0: takes 1 to"),
        ("bound too large", text.clone(), vec!["--max-ticks", "100000001"], "takes 1 to 100000000"),
        ("empty log", String::new(), vec![], "no CAN frames"),
        ("trailing garbage", format!("{first} hello world 123\n"), vec![], "unexpected `hello`"),
        ("CR line endings", text.replace('\n', "\r"), vec![], "CR-only line endings"),
        ("backwards", format!("{}\n{}\n", lines[5], lines[0]), vec![], "earlier than line 1"),
        ("two logs", format!("{text}{text}"), vec![], "two logs concatenated"),
        ("plus sign in data", format!("{ts} can0 123#+1\n"), vec![], "not hex data"),
        ("plus sign in id", format!("{ts} can0 +23#11\n"), vec![], "not a hex CAN ID"),
        ("FD length", format!("{ts} can0 123##1{}\n", "00".repeat(9)), vec![], "CAN FD length"),
        ("no sensor frames", format!("{ts} can0 7FF#00\n"), vec![], "none of the network's"),
        ("binary", "\u{0}\u{1}garbage\n".to_string(), vec![], "control character"),
    ];
    for (case, log, extra, want) in cases {
        std::fs::write(d.join("bad.log"), &log).unwrap();
        let o = replay(d, &net, "bad.log", "bad.jsonl", &extra);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{case}: {e}");
        assert!(e.contains(want), "{case}: {e}");
        assert_eq!(e.trim().lines().count(), 1, "{case}: {e}");
        assert!(!e.contains('\u{0}'), "{case}: raw bytes echoed");
        assert!(!d.join("bad.jsonl").exists(), "{case}: an output was written");
        assert_eq!(std::fs::read_to_string(d.join("bad.log")).unwrap(), log, "{case}");
    }
    // Invalid UTF-8 is named, not echoed.
    std::fs::write(d.join("bad.log"), b"(1.000000) can0 123#\xff\xfe\n").unwrap();
    let o = replay(d, &net, "bad.log", "bad.jsonl", &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("line 1: not UTF-8"), "{}", stderr(&o));
}

/// No command writes over what it reads, or over a directory or device.
#[test]
fn outputs_never_overwrite_inputs_or_non_files() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let net = logged_run(d);
    // Nor over a host-train run folder's own files (compare and --collect read them).
    std::fs::create_dir(d.join("trained")).unwrap();
    std::fs::write(d.join("trained/metrics.csv"), "env_steps\n").unwrap();
    for (args, file) in [
        (
            vec!["replay", "--candump", "bus.log", "--dbc", &net, "--out", "trained/metrics.csv"],
            "metrics.csv",
        ),
        (vec!["bus", "--seconds", "1", "--json", "trained/result.json"], "result.json"),
    ] {
        let o = sim(&args, d);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(&format!("`{file}` is a file of the run")), "{}", stderr(&o));
    }
    assert_eq!(std::fs::read_to_string(d.join("trained/metrics.csv")).unwrap(), "env_steps\n");
    assert!(!d.join("trained/result.json").exists());
    let log = std::fs::read(d.join("bus.log")).unwrap();
    for (out, want) in [
        ("bus.log", "also the --candump log"),
        ("./sub/../bus.log", "also the --candump log"),
        ("/dev/full", "not a regular file"),
        ("run", "not a regular file"),
    ] {
        std::fs::create_dir_all(d.join("sub")).unwrap();
        let o = replay(d, &net, "bus.log", out, &[]);
        assert_eq!(o.status.code(), Some(2), "{out}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{out}: {}", stderr(&o));
        assert_eq!(std::fs::read(d.join("bus.log")).unwrap(), log, "{out}: the log changed");
    }
    let o = replay(d, &net, "bus.log", &net, &[]);
    assert!(stderr(&o).contains("also the --dbc"), "{}", stderr(&o));
    let meta = std::fs::symlink_metadata("/dev/full").unwrap();
    assert!(!meta.is_file(), "/dev/full is still a device");
    // run --log-candump into the run's own outputs, or onto a directory: refused before
    // the run (no simulation output appears).
    let summary = std::fs::read(d.join("run/summary.json")).unwrap();
    let delay = format!("can:{net}");
    for (target, want) in
        [("run/summary.json", "also the run's output"), ("run", "not a regular file")]
    {
        let o = sim(
            &["run", "--delay", &delay, "--episodes", "1", "--quiet", "--out", "run"]
                .iter()
                .copied()
                .chain(["--log-candump", target])
                .collect::<Vec<_>>(),
            d,
        );
        assert_eq!(o.status.code(), Some(2), "{target}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{target}: {}", stderr(&o));
        assert!(String::from_utf8_lossy(&o.stdout).is_empty(), "{target}: it ran");
        assert_eq!(std::fs::read(d.join("run/summary.json")).unwrap(), summary);
    }
}

fn mkfifo(p: &Path) {
    let st = Command::new("mkfifo").arg(p).status().expect("mkfifo (coreutils)");
    assert!(st.success());
}

/// The general rule behind the named cases: no output replaces any file the command read,
/// the implicit ones included (the map beside a DBC), under any name (a hard link too), and
/// the input is left as it was.
#[test]
fn no_output_replaces_an_implicit_input_or_a_link_to_one() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let _ = logged_run(d);
    // The network copied here, so its map (read from beside it) can be an output path.
    let src = root().join("firmware-sim/networks");
    std::fs::copy(src.join("vehicle.dbc"), d.join("vehicle.dbc")).unwrap();
    std::fs::copy(src.join("vehicle.map.toml"), d.join("vehicle.map.toml")).unwrap();
    std::fs::hard_link(d.join("vehicle.map.toml"), d.join("map-link.toml")).unwrap();
    let map = std::fs::read(d.join("vehicle.map.toml")).unwrap();
    for out in ["vehicle.map.toml", "map-link.toml"] {
        let o = replay(d, "vehicle.dbc", "bus.log", out, &[]);
        assert_eq!(o.status.code(), Some(2), "replay --out {out}: {}", stderr(&o));
        assert!(stderr(&o).contains("command reads"), "{out}: {}", stderr(&o));
        assert_eq!(std::fs::read(d.join("vehicle.map.toml")).unwrap(), map, "{out}");
    }
    // bus --json over the map read beside the DBC.
    let o = sim(&["bus", "--dbc", "vehicle.dbc", "--seconds", "1", "--json", "map-link.toml"], d);
    assert_eq!(o.status.code(), Some(2), "bus --json: {}", stderr(&o));
    assert!(stderr(&o).contains("command reads"), "{}", stderr(&o));
    assert_eq!(std::fs::read(d.join("vehicle.map.toml")).unwrap(), map);
    // run --log-candump over the network it runs (the DBC, its map, a link to the map, a bus
    // TOML): refused before the simulation, so --out keeps its old files.
    std::fs::write(d.join("bus.toml"), "bitrate = 500000\n").unwrap();
    let summary = std::fs::read(d.join("run/summary.json")).unwrap();
    for (delay, target) in [
        ("can:vehicle.dbc", "vehicle.dbc"),
        ("can:vehicle.dbc", "vehicle.map.toml"),
        ("can:vehicle.dbc", "map-link.toml"),
        ("can:bus.toml", "bus.toml"),
    ] {
        let before = std::fs::read(d.join(target)).unwrap();
        let o = sim(
            &["run", "--delay", delay, "--episodes", "1", "--quiet", "--out", "run"]
                .iter()
                .copied()
                .chain(["--log-candump", target])
                .collect::<Vec<_>>(),
            d,
        );
        assert_eq!(o.status.code(), Some(2), "{target}: {}", stderr(&o));
        assert!(stderr(&o).contains("command reads"), "{target}: {}", stderr(&o));
        assert!(String::from_utf8_lossy(&o.stdout).is_empty(), "{target}: it ran");
        assert_eq!(std::fs::read(d.join(target)).unwrap(), before, "{target}");
        assert_eq!(std::fs::read(d.join("run/summary.json")).unwrap(), summary, "{target}");
    }
}

/// A replay killed before it renames its output into place leaves a temporary beside it;
/// the next replay to that output removes it (other files there are kept).
#[test]
fn a_killed_replay_leaves_no_temporary_after_the_next() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let net = logged_run(d);
    std::fs::write(d.join(".mine.tmp"), "not ours").unwrap();
    let temporaries = || -> Vec<String> {
        std::fs::read_dir(d)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.starts_with(".beliefs.jsonl.") && n.ends_with(".tmp"))
            .collect()
    };
    let o = Command::new(env!("CARGO_BIN_EXE_firmware-sim"))
        .args(["replay", "--candump", "bus.log", "--dbc", &net, "--out", "beliefs.jsonl"])
        .env("DA_KILL_AT_RENAME", "1")
        .current_dir(d)
        .output()
        .unwrap();
    assert!(!o.status.success(), "the kill did not happen");
    assert_eq!(temporaries().len(), 1, "the killed replay's temporary");
    assert!(!d.join("beliefs.jsonl").exists());
    let o = replay(d, &net, "bus.log", "beliefs.jsonl", &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(temporaries().is_empty(), "{:?}", temporaries());
    assert!(d.join("beliefs.jsonl").exists());
    assert!(d.join(".mine.tmp").exists(), "another program's temporary is kept");
}

/// A FIFO with no writer where a file is read is refused at once, naming the path and what
/// it is (it used to block `open` forever).
#[test]
fn a_fifo_is_refused_where_a_file_is_read() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    mkfifo(&d.join("pipe"));
    let src = root().join("firmware-sim/networks");
    std::fs::copy(src.join("vehicle.dbc"), d.join("vehicle.dbc")).unwrap();
    std::fs::copy(src.join("vehicle.map.toml"), d.join("vehicle.map.toml")).unwrap();
    let cases: Vec<Vec<&str>> = vec![
        vec!["run", "--model", "pipe", "--episodes", "1"],
        vec!["run", "--delay", "can:pipe.toml", "--episodes", "1"],
        vec!["bus", "--dbc", "pipe", "--seconds", "1"],
        vec!["replay", "--candump", "pipe", "--dbc", "vehicle.dbc", "--out", "o.jsonl"],
        vec!["rollout", "--task", "half-cheetah", "--state", "pipe", "--actions", "pipe"],
    ];
    std::fs::rename(d.join("pipe"), d.join("pipe.toml")).unwrap();
    mkfifo(&d.join("pipe"));
    for args in cases {
        let start = std::time::Instant::now();
        let o = sim(&args, d);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(e.contains("FIFO") && e.contains("pipe"), "{args:?}: {e}");
        assert!(start.elapsed() < std::time::Duration::from_secs(60), "{args:?} took long");
    }
}

/// What a CAN engineer's logs hold: a second interface (refused unless one is named with
/// `--interface`, then the other's frames are skipped and counted), sensor frames shorter
/// than the DBC's message and CAN FD frames on a classic network (counted as malformed in
/// the summary, not decoded).
#[test]
fn interfaces_short_frames_and_fd_frames_on_a_classic_network() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let net = logged_run(d);
    let text = std::fs::read_to_string(d.join("bus.log")).unwrap();
    let edit = |name: &str, f: &dyn Fn(&str) -> String| {
        let t: String = text
            .lines()
            .enumerate()
            .map(|(i, l)| if i % 2 == 1 { f(l) } else { l.to_string() } + "\n")
            .collect();
        std::fs::write(d.join(name), t).unwrap();
    };
    let stdout = |o: &Output| String::from_utf8_lossy(&o.stdout).into_owned();
    // Every other frame on can1.
    edit("two.log", &|l| l.replace(" can0 ", " can1 "));
    let o = replay(d, &net, "two.log", "two.jsonl", &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("can1") && stderr(&o).contains("--interface can0"),
        "{}",
        stderr(&o)
    );
    let o = replay(d, &net, "two.log", "two.jsonl", &["--interface", "can0"]);
    // Every tick lost a message to can1: no observation completes, which the replay says
    // (after its summary line) and fails on.
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(stderr(&o).contains("no frame in") && stderr(&o).contains("no complete observation"));
    let half = text.lines().count() / 2;
    assert!(
        stdout(&o).contains(&format!("({half} on other interfaces than can0, skipped)")),
        "{}",
        stdout(&o)
    );
    // Every other frame cut to its first 4 bytes (DLC 4 of the DBC's 8).
    edit("short.log", &|l| {
        let (head, data) = l.rsplit_once('#').unwrap();
        format!("{head}#{}", &data[..data.len().min(8)])
    });
    let o = replay(d, &net, "short.log", "short.jsonl", &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let line = stdout(&o);
    let malformed: usize = line
        .split(" malformed")
        .next()
        .and_then(|s| s.rsplit('(').next())
        .and_then(|s| s.trim().parse().ok())
        .unwrap_or_else(|| panic!("no malformed count: {line}"));
    assert!(malformed > 0, "{line}");
    // Every other frame as CAN FD (`##` and a flags digit) on the classic network.
    edit("fd.log", &|l| l.replacen('#', "##0", 1));
    let o = replay(d, &net, "fd.log", "fd.jsonl", &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(!stdout(&o).contains("(0 malformed"), "{}", stdout(&o));
    // The unmodified log has none.
    let o = replay(d, &net, "bus.log", "ok.jsonl", &[]);
    assert!(stdout(&o).contains("(0 malformed"), "{}", stdout(&o));
}

/// A Unix socket where a file is read is named as a socket (the OS's own error was a raw
/// "No such device or address").
#[test]
fn a_socket_is_refused_where_a_file_is_read() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let _listener = std::os::unix::net::UnixListener::bind(d.join("sock")).unwrap();
    for args in [
        vec!["run", "--model", "sock", "--episodes", "1"],
        vec!["replay", "--log", "sock", "--out", "o.jsonl"],
    ] {
        let o = sim(&args, d);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        let e = stderr(&o);
        assert!(
            e.contains("sock") && e.contains("is a socket, not a regular file"),
            "{args:?}: {e}"
        );
    }
}
