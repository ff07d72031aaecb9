//! `host-train sweep` end to end on quick runs: the local pool (skips finished runs, resumes
//! killed ones to the same numbers, collects from published files alone) and the Slurm path
//! on a real single-node slurmctld + slurmd (Debian's slurm-wlm, `scripts/setup.sh`).

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

fn ht(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_host-train")).args(args).current_dir(dir).output().unwrap()
}

/// Starts a local pool of quick runs in `dir` (`host-train sweep plan.toml --out OUT --jobs 1
/// --quick --quiet`, then `extra`), one worker at a time, its standard output to `stdout`.
fn spawn_pool(dir: &Path, out: &str, extra: &[&str], stdout: Stdio) -> Child {
    Command::new(env!("CARGO_BIN_EXE_host-train"))
        .args(["sweep", "plan.toml", "--out", out, "--jobs", "1", "--quick", "--quiet"])
        .args(extra)
        .current_dir(dir)
        .stdout(stdout)
        .spawn()
        .unwrap()
}

/// Polls `done` every `poll_ms` milliseconds until it holds; fails with `what()` after `secs`
/// seconds.
fn wait_until(secs: u64, poll_ms: u64, mut done: impl FnMut() -> bool, what: impl Fn() -> String) {
    let deadline = Instant::now() + Duration::from_secs(secs);
    while !done() {
        assert!(Instant::now() < deadline, "{}", what());
        std::thread::sleep(Duration::from_millis(poll_ms));
    }
}

/// Sends `signal` to a child process.
fn send(child: &Child, signal: libc::c_int) {
    // SAFETY: kill with a child's pid and a signal number; no memory involved.
    assert_eq!(unsafe { libc::kill(child.id() as i32, signal) }, 0);
}

fn ok(o: Output) -> String {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8_lossy(&o.stdout).into_owned()
}

const PLAN: &str = r#"
name = "t"
steps = 300
seeds = [0, 1]
[[part]]
name = "delays"
task = "half-cheetah"
train = "uniform:0:10"
eval = ["uniform:0:10"]
methods = ["da", "memoryless", "da-inference"]
[[part.cell]]
method = "undelayed"
eval = ["fixed:0"]
"#;

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// Copies a run folder's latest checkpoint (and its `latest` pointer) into the run folder `to`,
/// as a plan's header tells a user to continue a run under another cell.
fn copy_latest_checkpoint(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    let ckpt = read(&from.join("latest"));
    let copied = Command::new("cp")
        .arg("-r")
        .args([from.join("latest"), from.join(ckpt.trim())])
        .arg(to)
        .status()
        .unwrap();
    assert!(copied.success());
}

/// A run's evaluation results without its wall-clock time.
fn evals(sweep: &Path, id: &str) -> serde_json::Value {
    let v: serde_json::Value =
        serde_json::from_str(&read(&sweep.join("runs").join(id).join("result.json"))).unwrap();
    serde_json::json!([v["evals"], v["env_steps"], v["updates"]])
}

const RUNS: [&str; 6] = [
    "half-cheetah.da.uniform-0-10.s0",
    "half-cheetah.da.uniform-0-10.s1",
    "half-cheetah.memoryless.uniform-0-10.s0",
    "half-cheetah.memoryless.uniform-0-10.s1",
    "half-cheetah.undelayed.s0",
    "half-cheetah.undelayed.s1",
];

#[test]
fn local_pool_runs_skips_resumes_and_collects() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    let out = ok(ht(
        &["sweep", "plan.toml", "--out", "a", "--jobs", "2", "--quick", "--publish", "pub"],
        d,
    ));
    assert!(out.contains("6 finished now, 0 already finished"), "{out}");
    // Not a terminal: plain progress lines instead of a bar, while runs are going.
    assert!(
        out.lines().any(|l| l.starts_with("progress: ") && l.contains(" env steps (")),
        "{out}"
    );
    let csv = read(&d.join("a/results.csv"));
    let lines: Vec<&str> = csv.lines().collect();
    assert_eq!(lines.len(), 5, "{csv}");
    assert!(
        lines[1].starts_with("delays,half-cheetah,da,uniform:0:10,belief,uniform:0:10,2,2,"),
        "{csv}"
    );
    assert!(
        lines[3].starts_with("delays,half-cheetah,da-inference,none,belief,uniform:0:10,2,2,"),
        "{csv}"
    );
    assert!(
        lines[4].starts_with("delays,half-cheetah,undelayed,none,belief,fixed:0,2,2,"),
        "{csv}"
    );
    // memoryless is tested against da: a p-value in (0, 1].
    let p: f64 = lines[2].split(',').nth(16).unwrap().parse().unwrap();
    assert!(p > 0.0 && p <= 1.0, "{csv}");
    assert!(
        read(&d.join("a/results.md"))
            .contains("| memoryless | uniform:0:10 | uniform:0:10 (memoryless) | 2/2 |")
    );
    assert_eq!(&std::fs::read(d.join("a/curves-half-cheetah.png")).unwrap()[1..4], b"PNG");

    // Again: nothing to do, nothing rewritten.
    let before = read(&d.join("a/runs").join(RUNS[0]).join("result.json"));
    let out = ok(ht(&["sweep", "plan.toml", "--out", "a", "--jobs", "2", "--quick"], d));
    assert!(out.contains("0 finished now, 6 already finished"), "{out}");
    assert_eq!(before, read(&d.join("a/runs").join(RUNS[0]).join("result.json")));

    // The published files alone (result.json + metrics.csv per run) collect to the same table;
    // the run's blob is published beside them, byte-equal to the run's own.
    let mut published: Vec<String> = std::fs::read_dir(d.join("pub/runs").join(RUNS[0]))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    published.sort();
    assert_eq!(published, ["metrics.csv", "model.blob", "result.json"]);
    let blob = |dir: &str| std::fs::read(d.join(dir).join("runs").join(RUNS[0]).join("model.blob"));
    assert_eq!(blob("pub").unwrap(), blob("a").unwrap());
    ok(ht(&["sweep", "plan.toml", "--out", "pub", "--collect", "--quick"], d));
    assert_eq!(read(&d.join("pub/results.csv")), csv);
    // Result files that do not fit the plan are named and refused (exit 2), and no table is
    // written (a table without them would read as complete); a table with fewer runs than
    // the plan says so (exit 3).
    let copy = |to: &str| {
        for id in RUNS {
            let (from, to) = (d.join("pub/runs").join(id), d.join(to).join("runs").join(id));
            std::fs::create_dir_all(&to).unwrap();
            for f in ["result.json", "metrics.csv"] {
                std::fs::copy(from.join(f), to.join(f)).unwrap();
            }
        }
    };
    let result = |dir: &str| d.join(dir).join("runs").join(RUNS[0]).join("result.json");
    let text = read(&result("pub"));
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mean = v["evals"][0]["mean_return"].as_f64().unwrap();
    for (case, bad, want) in [
        ("garbage", "{ not json".to_string(), "result.json"),
        (
            "mean",
            text.replacen(&format!("\"mean_return\": {mean}"), "\"mean_return\": -99999.0", 1),
            "not the mean of its returns",
        ),
        ("seed", text.replacen("\"seed\": 0,", "\"seed\": 7,", 1), "seed is \"7\""),
        ("id", text.replacen(RUNS[0], RUNS[1], 1), "id is"),
    ] {
        copy("bad");
        assert_ne!(bad, text, "{case}: the corruption changed nothing");
        std::fs::write(result("bad"), &bad).unwrap();
        let o = ht(&["sweep", "plan.toml", "--out", "bad", "--collect", "--quick"], d);
        let e = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(2), "{case}: {e}");
        assert!(e.contains(want), "{case}: {e}");
        assert!(e.contains("no table was written"), "{case}: {e}");
        for f in ["results.md", "results.csv"] {
            assert!(!d.join("bad").join(f).exists(), "{case}: {f} written");
        }
    }
    copy("part");
    std::fs::remove_dir_all(d.join("part/runs").join(RUNS[0])).unwrap();
    let o = ht(&["sweep", "plan.toml", "--out", "part", "--collect", "--quick"], d);
    assert_eq!(o.status.code(), Some(3), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("5 of the plan's 6 runs"), "{o:?}");
    // A new sweep folder with the same publish folder (another machine, or the sweep folder
    // lost): the published runs are not trained again.
    let out = ok(ht(
        &["sweep", "plan.toml", "--out", "c", "--jobs", "2", "--quick", "--publish", "pub"],
        d,
    ));
    assert!(out.contains("0 finished now, 6 already finished"), "{out}");

    // Killed mid-run: the next sweep resumes from the checkpoints to the same numbers.
    let mut pool = spawn_pool(d, "b", &[], Stdio::null());
    // Any run caught between its first checkpoint and its result.
    let mid_run = |id: &&&str| {
        let r = d.join("b/runs").join(id);
        r.join("latest").exists() && !r.join("result.json").exists()
    };
    let deadline = Instant::now() + Duration::from_secs(120);
    let first = loop {
        if let Some(id) = RUNS.iter().find(mid_run) {
            break d.join("b/runs").join(id);
        }
        assert!(Instant::now() < deadline, "no checkpoint appeared");
        assert!(pool.try_wait().unwrap().is_none(), "the sweep ended before it could be killed");
        std::thread::sleep(Duration::from_millis(2));
    };
    pool.kill().unwrap();
    pool.wait().unwrap();
    // The worker died with the pool: its run folder's lock is free.
    let lock = std::fs::File::open(first.join(".lock")).unwrap();
    // SAFETY: flock on a file this test owns.
    let locked = || unsafe {
        libc::flock(std::os::fd::AsRawFd::as_raw_fd(&lock), libc::LOCK_EX | libc::LOCK_NB) == 0
    };
    wait_until(10, 20, locked, || "the worker outlived the killed sweep".into());
    drop(lock);
    assert!(!first.join("result.json").exists());
    let out = ok(ht(&["sweep", "plan.toml", "--out", "b", "--jobs", "2", "--quick"], d));
    assert!(out.contains("6 finished now"), "{out}");
    for id in RUNS {
        assert_eq!(evals(&d.join("a"), id), evals(&d.join("b"), id), "{id}");
    }
}

#[test]
fn bad_plans_and_arguments_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("plan.toml"), PLAN.replace("\"memoryless\"", "\"memoryles\"")).unwrap();
    let o = ht(&["sweep", "plan.toml", "--quick"], d);
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("plan.toml") && err.contains("memoryles"), "{err}");
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    let o = ht(&["sweep", "plan.toml", "--index", "6", "--quick"], d);
    assert!(String::from_utf8_lossy(&o.stderr).contains("the plan has 6 runs"), "{o:?}");
    let o = ht(&["sweep", "missing.toml"], d);
    assert!(String::from_utf8_lossy(&o.stderr).contains("missing.toml"), "{o:?}");
    // --jobs means nothing where nothing runs here: refused, not ignored.
    for mode in ["--list", "--slurm", "--collect"] {
        let o = ht(&["sweep", "plan.toml", mode, "--jobs", "2"], d);
        assert_eq!(o.status.code(), Some(2), "{mode}");
        assert!(String::from_utf8_lossy(&o.stderr).contains("--jobs"), "{mode}: {o:?}");
    }
    // A Slurm setting that would add a line to the script is refused before it is written.
    let bad = PLAN.replacen(
        "[[part]]",
        "[slurm]\ntime = \"01:00:00\\n#SBATCH --wrap=rm\"\n\n[[part]]",
        1,
    );
    std::fs::write(d.join("bad.toml"), bad).unwrap();
    let o = ht(&["sweep", "bad.toml", "--slurm", "--out", "s"], d);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("time"), "{o:?}");
    assert!(!d.join("s/sweep.sbatch").exists());
    // The sweep folder from the command line reaches `#SBATCH --output=` unquoted: a path
    // that would end the value early, use Slurm's `%` patterns or add a line is refused, and
    // nothing is written.
    for out in ["s p", "s\n#SBATCH --wrap=rm", "s%A", "s'q", "s#c"] {
        let o = ht(&["sweep", "plan.toml", "--slurm", "--out", out], d);
        assert_eq!(o.status.code(), Some(2), "{out:?}: {o:?}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("#SBATCH --output") && e.lines().count() == 1, "{out:?}: {e}");
        assert!(!d.join(out).exists(), "{out:?} was created");
    }
    // A plain path still works.
    let o = ht(&["sweep", "plan.toml", "--slurm", "--out", "plain-dir"], d);
    assert!(o.status.success(), "{o:?}");
    assert!(d.join("plain-dir/sweep.sbatch").exists());
    // A plan kept among the runs it makes (as a run's worker.log, which the worker appends
    // to, or anywhere under the sweep's or the publish folder's runs/) is refused before any
    // run starts, and stays as it was.
    let id = "half-cheetah.da.uniform-0-10.s0";
    let run = d.join("sw/runs").join(id);
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("worker.log"), PLAN).unwrap();
    std::fs::create_dir_all(d.join("pub/runs")).unwrap();
    std::fs::write(d.join("pub/runs/plan.toml"), PLAN).unwrap();
    let log = format!("sw/runs/{id}/worker.log");
    for (plan, extra) in [(log.as_str(), vec![]), ("pub/runs/plan.toml", vec!["--publish", "pub"])]
    {
        let mut args = vec!["sweep", plan, "--out", "sw", "--quick", "--jobs", "1"];
        args.extend(extra);
        let o = ht(&args, d);
        assert_eq!(o.status.code(), Some(2), "{plan}: {o:?}");
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(e.contains("runs/") && e.contains("keep it outside"), "{plan}: {e}");
        assert_eq!(std::fs::read_to_string(d.join(plan)).unwrap(), PLAN, "{plan} changed");
    }
    assert!(!run.join("progress").exists(), "a run started");
}

/// A single-node Slurm cluster in a temporary folder, stopped on drop.
struct Slurm {
    dir: PathBuf,
    conf: PathBuf,
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn sh(cmd: &str, args: &[&str]) -> String {
    let o = Command::new(cmd).args(args).output().unwrap_or_else(|e| {
        panic!("{cmd}: {e} (Debian's slurm-wlm is needed: scripts/setup.sh installs it)")
    });
    String::from_utf8_lossy(&o.stdout).trim().to_string()
}

impl Slurm {
    fn start(dir: &Path) -> Slurm {
        let host = sh("hostname", &["-s"]);
        let user = sh("id", &["-un"]);
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        for sub in ["state", "spool"] {
            std::fs::create_dir_all(dir.join(sub)).unwrap();
        }
        let d = dir.display();
        let conf = dir.join("slurm.conf");
        let (ctl_port, d_port) = (free_port(), free_port());
        std::fs::write(
            &conf,
            format!(
                "ClusterName=datest\nSlurmctldHost={host}\nSlurmctldPort={ctl_port}\nSlurmdPort={d_port}\n\
                 AuthType=auth/none\nCredType=cred/none\nSlurmUser={user}\nSlurmdUser={user}\n\
                 ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nSelectType=select/cons_tres\n\
                 SelectTypeParameters=CR_Core\nStateSaveLocation={d}/state\nSlurmdSpoolDir={d}/spool\n\
                 SlurmctldPidFile={d}/slurmctld.pid\nSlurmdPidFile={d}/slurmd.pid\n\
                 SlurmctldLogFile={d}/slurmctld.log\nSlurmdLogFile={d}/slurmd.log\nReturnToService=2\n\
                 MpiDefault=none\nJobAcctGatherType=jobacct_gather/none\n\
                 AccountingStorageType=accounting_storage/none\nSchedulerType=sched/backfill\n\
                 NodeName={host} CPUs={cpus} RealMemory=4000 State=UNKNOWN\n\
                 PartitionName=debug Nodes={host} Default=YES MaxTime=INFINITE State=UP\n"
            ),
        )
        .unwrap();
        let c = conf.to_string_lossy().into_owned();
        let s = Slurm { dir: dir.to_path_buf(), conf };
        for (daemon, args) in [("slurmctld", vec!["-c", "-f", &c]), ("slurmd", vec!["-f", &c])] {
            let st = Command::new(daemon).args(&args).status().unwrap_or_else(|e| {
                panic!("{daemon}: {e} (Debian's slurm-wlm is needed: scripts/setup.sh installs it)")
            });
            assert!(st.success(), "{daemon} did not start: {}", s.log());
        }
        let idle = || s.run("sinfo", &["-h", "-o", "%T"]) == "idle";
        wait_until(60, 250, idle, || format!("the node never became idle: {}", s.log()));
        s
    }

    fn run(&self, cmd: &str, args: &[&str]) -> String {
        let o = Command::new(cmd).args(args).env("SLURM_CONF", &self.conf).output().unwrap();
        String::from_utf8_lossy(&o.stdout).trim().to_string()
    }

    fn log(&self) -> String {
        ["slurmctld.log", "slurmd.log"]
            .iter()
            .map(|f| std::fs::read_to_string(self.dir.join(f)).unwrap_or_default())
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Slurm {
    fn drop(&mut self) {
        for pid in ["slurmd.pid", "slurmctld.pid"] {
            if let Ok(p) = std::fs::read_to_string(self.dir.join(pid)) {
                let _ = Command::new("kill").arg(p.trim()).status();
            }
        }
    }
}

#[test]
fn slurm_job_array_on_a_real_single_node_cluster() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plan = r#"
name = "slurm-test"
steps = 300
seeds = [0, 1]
[slurm]
cpus_per_task = 1
time = "00:10:00"
[[part]]
name = "p"
task = "half-cheetah"
train = "uniform:0:10"
eval = ["uniform:0:10"]
methods = ["da"]
"#;
    std::fs::write(d.join("plan.toml"), plan).unwrap();
    let out = ok(ht(&["sweep", "plan.toml", "--out", "s", "--slurm", "--quick"], d));
    assert!(out.contains("2 array tasks"), "{out}");
    let slurm = Slurm::start(&d.join("cluster"));
    let submitted =
        slurm.run("sbatch", &["--parsable", &d.join("s/sweep.sbatch").to_string_lossy()]);
    let job: String = submitted.chars().take_while(|c| c.is_ascii_digit()).collect();
    assert!(!job.is_empty(), "sbatch printed `{submitted}`: {}", slurm.log());
    let done = || slurm.run("squeue", &["-h", "-j", &job]).is_empty();
    wait_until(300, 500, done, || format!("the array did not finish: {}", slurm.log()));
    let out = ok(ht(&["sweep", "plan.toml", "--out", "s", "--collect", "--quick"], d));
    assert!(out.contains("2 of 2 runs finished"), "{out}\n{}", slurm.log());
    assert!(out.contains("| da | uniform:0:10 | uniform:0:10 (belief) | 2/2 |"), "{out}");
    // Each array task ran its own run, logged under Slurm's job id.
    for i in 0..2 {
        assert!(d.join(format!("s/slurm/{job}_{i}.out")).exists());
    }
    // The same plan in a local pool gives the same numbers as the cluster.
    ok(ht(&["sweep", "plan.toml", "--out", "l", "--jobs", "2", "--quick"], d));
    for id in ["half-cheetah.da.uniform-0-10.s0", "half-cheetah.da.uniform-0-10.s1"] {
        assert_eq!(evals(&d.join("s"), id), evals(&d.join("l"), id), "{id}");
    }
    drop(slurm);
}

/// The sweep trains `da-inference` cells on the `undelayed` run: the two methods must train
/// to the same weights (only their periodic evaluations and provenance differ).
#[test]
fn da_inference_trains_exactly_as_undelayed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    for m in ["undelayed", "da-inference"] {
        ok(ht(&["train", "--quick", "--method", m, "--seed", "3", "--out", m, "--quiet"], d));
    }
    let a = std::fs::read(d.join("undelayed/model.blob")).unwrap();
    let b = std::fs::read(d.join("da-inference/model.blob")).unwrap();
    let (wa, wb) =
        (filter_core::Weights::parse(&a).unwrap(), filter_core::Weights::parse(&b).unwrap());
    assert_eq!((wa.provenance.method, wb.provenance.method), ("undelayed", "da-inference"));
    for (i, name) in filter_core::blob::TENSOR_NAMES.iter().enumerate() {
        let (x, y): (Vec<f32>, Vec<f32>) =
            (wa.tensor(i).iter().collect(), wb.tensor(i).iter().collect());
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()) && x.len() == y.len(),
            "{name}"
        );
    }
    // Their training curves differ: da-inference evaluates under delays.
    assert_ne!(read(&d.join("undelayed/metrics.csv")), read(&d.join("da-inference/metrics.csv")));
}

/// A quantisation-aware cell (`qat_from`): an f32 run's checkpoint copied into its folder is
/// continued quantisation-aware from that step, to the same blob as the cell trained from
/// scratch (f32 up to the step, then quantisation-aware); its blob is int8 and says so, and
/// its row names it (`da+qat100`).
#[test]
fn a_quantisation_aware_cell_continues_a_copied_f32_run() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plan = |steps: u64, qat: bool| {
        let cell = if qat { "[[part.cell]]\nmethod = \"da\"\nqat_from = 100\n" } else { "" };
        format!(
            "name = \"q\"\nsteps = {steps}\nseeds = [0]\n[[part]]\nname = \"p\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\nmethods = [\"da\"]\n{cell}"
        )
    };
    std::fs::write(d.join("f32.toml"), plan(100, false)).unwrap();
    std::fs::write(d.join("qat.toml"), plan(300, true)).unwrap();
    ok(ht(&["sweep", "f32.toml", "--out", "a", "--quick"], d));
    let (f32_run, qat_run) =
        ("half-cheetah.da.uniform-0-10.s0", "half-cheetah.da.uniform-0-10.qat100.s0");
    let to = d.join("b/runs").join(qat_run);
    copy_latest_checkpoint(&d.join("a/runs").join(f32_run), &to);
    let out = ok(ht(&["sweep", "qat.toml", "--out", "b", "--quick", "--run", qat_run], d));
    assert!(out.contains(qat_run), "{out}");
    ok(ht(&["sweep", "qat.toml", "--out", "c", "--quick", "--run", qat_run], d));
    let blob = |s: &str| std::fs::read(d.join(s).join("runs").join(qat_run).join("model.blob"));
    let (copied_blob, fresh_blob) = (blob("b").unwrap(), blob("c").unwrap());
    let metrics = |s: &str| read(&d.join(s).join("runs").join(qat_run).join("metrics.csv"));
    assert_eq!(metrics("b"), metrics("c"));
    assert!(copied_blob == fresh_blob, "the copied f32 run continued differs from a fresh one");
    let w = filter_core::Weights::parse(&copied_blob).unwrap();
    assert_eq!(w.encoding, filter_core::blob::Encoding::Int8Rows);
    let learner = w.learner.unwrap().to_string();
    assert!(learner.ends_with("from env step 100"), "{learner}");
    let result = read(&to.join("result.json"));
    assert!(result.contains("\"qat_from\": 100"), "{result}");
    // Exit 3: the plan's f32 run is not in this sweep folder.
    let o = ht(&["sweep", "qat.toml", "--out", "b", "--quick", "--collect"], d);
    assert_eq!(o.status.code(), Some(3), "{}", String::from_utf8_lossy(&o.stderr));
    let md = read(&d.join("b/results.md"));
    assert!(md.contains("| da+qat100 | uniform:0:10 |"), "{md}");
}

/// A run's training seconds are those its checkpoint holds: work a kill lost after the last
/// checkpoint (the folder's `train-seconds`, written every episode) is redone on resume and
/// counted once. A checkpoint written before it kept the figure continues from the folder's.
#[test]
fn a_resumed_run_counts_the_training_its_checkpoint_holds() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let plan = |steps: u64| {
        format!(
            "name = \"s\"\nsteps = {steps}\nseeds = [0]\n[[part]]\nname = \"p\"\ntask = \"half-cheetah\"\ntrain = \"uniform:0:10\"\neval = [\"uniform:0:10\"]\nmethods = [\"memoryless\"]\n"
        )
    };
    std::fs::write(d.join("short.toml"), plan(100)).unwrap();
    std::fs::write(d.join("long.toml"), plan(300)).unwrap();
    let id = "half-cheetah.memoryless.uniform-0-10.s0";
    let seconds = |sweep: &str| -> f64 {
        let v: serde_json::Value =
            serde_json::from_str(&read(&d.join(sweep).join("runs").join(id).join("result.json")))
                .unwrap();
        v["train_seconds"].as_f64().unwrap()
    };
    // A lost stretch far longer than any quick run: the folder says 100,000 s, the checkpoint
    // less than the short run's whole wall clock.
    let lost = 100_000.0;
    for (sweep, keeps_its_figure) in [("a", true), ("b", false)] {
        let started = Instant::now();
        ok(ht(&["sweep", "short.toml", "--out", sweep, "--quick", "--run", id], d));
        let short_wall = started.elapsed().as_secs_f64();
        let run = d.join(sweep).join("runs").join(id);
        let state_path = run.join(read(&run.join("latest")).trim()).join("state.json");
        let mut state: serde_json::Value = serde_json::from_str(&read(&state_path)).unwrap();
        let at_checkpoint = state["train_seconds"].as_f64().expect("the checkpoint's seconds");
        assert!(at_checkpoint > 0.0 && at_checkpoint <= short_wall, "{at_checkpoint}");
        assert!((seconds(sweep) - at_checkpoint).abs() < 1.0, "{}", seconds(sweep));
        if !keeps_its_figure {
            state.as_object_mut().unwrap().remove("train_seconds");
            std::fs::write(&state_path, state.to_string()).unwrap();
        }
        std::fs::write(run.join("train-seconds"), format!("{lost:.1}\n")).unwrap();
        let started = Instant::now();
        ok(ht(&["sweep", "long.toml", "--out", sweep, "--quick", "--run", id], d));
        let long_wall = started.elapsed().as_secs_f64();
        let total = seconds(sweep);
        if keeps_its_figure {
            assert!(
                total > at_checkpoint && total <= at_checkpoint + long_wall,
                "{total} s: the checkpoint's {at_checkpoint} s plus at most {long_wall} s"
            );
        } else {
            assert!(total > lost && total <= lost + long_wall, "{total} s");
        }
        assert_eq!(read(&run.join("train-seconds")).trim(), format!("{total:.1}"));
    }
}

#[test]
fn every_committed_plan_loads_and_names_its_runs() {
    // The plans in plans/ are what results/ were made with: each must still parse and expand
    // (a renamed setting or a tightened bound would otherwise surface only when rerun).
    let plans = Path::new(env!("CARGO_MANIFEST_DIR")).join("../plans");
    let (mut n, mut retired) = (0, 0);
    for entry in std::fs::read_dir(&plans).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        // A plan of the retired posture settings says so in its header and is refused by
        // name; every other plan loads.
        let text = read(&path);
        if text.contains("retired posture setting") {
            let e = host_train::sweep::plan::Grid::load(&path).unwrap_err().to_string();
            assert!(e.contains(host_train::retired::LAST_BINARY), "{}: {e}", path.display());
            retired += 1;
            continue;
        }
        let grid = host_train::sweep::plan::Grid::load(&path)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert!(!grid.runs.is_empty(), "{}: no runs", path.display());
        let name = path.file_stem().unwrap().to_str().unwrap();
        assert_eq!(
            grid.plan.name,
            name,
            "{}: the sweep folder follows the plan's name",
            path.display()
        );
        n += 1;
    }
    assert!(n >= 5, "{n} plans in {}", plans.display());
    assert!(retired >= 1, "the retired plans are still in {}", plans.display());
}

/// Before it starts, the pool says what is left and, once runs of the sweep have finished, how
/// long the rest takes at their speed; stopped by SIGINT it stops its workers and prints each
/// unfinished run's resume command with the pool's options (exit code 130).
#[test]
fn the_pool_estimates_the_time_left_and_prints_resume_commands_when_interrupted() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    let first = ok(ht(&["sweep", "plan.toml", "--out", "i", "--run", RUNS[0], "--quick"], d));
    let _ = first;
    let pool = spawn_pool(d, "i", &["--threads", "1", "--publish", "pub"], Stdio::piped());
    // Wait until a run other than the finished one has moved.
    let moving = |id: &&str| d.join("i/runs").join(id).join("progress").exists();
    wait_until(120, 5, || RUNS[1..].iter().any(moving), || "no run started".into());
    send(&pool, libc::SIGINT);
    let o = pool.wait_with_output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(130), "{out}");
    assert!(
        out.contains("5 runs to run or resume")
            && out.contains("at the speed of this sweep's finished runs"),
        "{out}"
    );
    assert!(out.contains("interrupted: 5 runs not finished"), "{out}");
    // The pool names the plan and the sweep folder by their absolute paths.
    let (plan, sweep) = (d.join("plan.toml"), d.join("i"));
    let prefix = format!("host-train sweep {} --out {}", plan.display(), sweep.display());
    // They carry the pool's options (the publish folder by its absolute path).
    let same = format!("--threads 1 --quick --publish {}", d.join("pub").display());
    for id in &RUNS[1..] {
        let cmd = format!("resume it with: {prefix} --run {id} {same}");
        assert!(out.lines().any(|l| l.contains(id) && l.ends_with(&cmd)), "{id}: {out}");
    }
    assert!(out.contains(&format!("or the whole sweep: {prefix} --jobs 1 {same}")), "{out}");
}

/// One run started on its own (`--run`, as the plans' comments give it), stopped by SIGTERM,
/// prints its resume command with its own options and exits with 130; following the command
/// finishes the run.
#[test]
fn a_single_run_prints_its_resume_command_when_interrupted() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    let id = RUNS[1];
    let args = ["sweep", "plan.toml", "--out", "i", "--run", id, "--quick", "--quiet"];
    let run = Command::new(env!("CARGO_BIN_EXE_host-train"))
        .args(args)
        .args(["--threads", "1"])
        .current_dir(d)
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let started = || d.join("i/runs").join(id).join("progress").exists();
    wait_until(120, 5, started, || "the run did not start".into());
    send(&run, libc::SIGTERM);
    let o = run.wait_with_output().unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert_eq!(o.status.code(), Some(130), "{out}");
    let (plan, sweep) = (d.join("plan.toml"), d.join("i"));
    let cmd = format!(
        "resume it with: host-train sweep {} --out {} --run {id} --threads 1 --quick",
        plan.display(),
        sweep.display()
    );
    assert!(out.contains("interrupted: 1 run not finished"), "{out}");
    assert!(out.lines().any(|l| l.contains(id) && l.ends_with(&cmd)), "{out}");
    let resume: Vec<&str> = cmd["resume it with: host-train ".len()..].split(' ').collect();
    ok(ht(&resume, d));
    assert!(d.join("i/runs").join(id).join("result.json").exists(), "the resumed run finished");
}

/// Before any run has finished, the estimate comes from the unfinished runs' progress so far
/// (their recorded training seconds over the env steps they reached): two runs at 100 of
/// 300 steps after 10 s and 20 s give 45 s per 300 steps, and 6 runs with 1,600 steps left
/// on one worker about 240 s. The second run is a checkpoint copied into its folder, with
/// no progress file yet: its steps are the checkpoint's.
#[test]
fn the_pool_estimates_the_time_left_from_unfinished_runs() {
    use std::io::BufRead;
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    for (id, secs, copied) in [(RUNS[0], "10.0", false), (RUNS[1], "20.0", true)] {
        let run = d.join("i/runs").join(id);
        std::fs::create_dir_all(&run).unwrap();
        if copied {
            std::fs::create_dir_all(run.join("ckpt-000001")).unwrap();
            std::fs::write(run.join("ckpt-000001/state.json"), r#"{"env_steps": 100}"#).unwrap();
            std::fs::write(run.join("latest"), "ckpt-000001").unwrap();
        } else {
            std::fs::write(run.join("progress"), "100\n").unwrap();
        }
        std::fs::write(run.join("train-seconds"), format!("{secs}\n")).unwrap();
    }
    let mut pool = spawn_pool(d, "i", &[], Stdio::piped());
    // The pool names the sweep, then gives the estimate, before it starts a worker.
    let mut line = String::new();
    let mut out = std::io::BufReader::new(pool.stdout.take().unwrap());
    while !line.contains("env steps left") {
        line.clear();
        assert!(out.read_line(&mut line).unwrap() > 0, "no estimate");
    }
    send(&pool, libc::SIGINT);
    let _ = pool.wait();
    assert!(
        line.contains("6 runs to run or resume, 1600 env steps left")
            && line.contains(
                "at the speed of this sweep's unfinished runs so far (45s per 300 env steps"
            )
            && line.contains("about 0h04m with 1 workers"),
        "{line}"
    );
}

/// `--publish` loads the blob before it copies it (a corrupt model.blob is not published),
/// and a `--quick` run does not replace a full run's published result of the same id.
#[test]
fn publish_checks_the_blob_and_keeps_full_results() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    let id = RUNS[0];
    let run = |publish: &str| {
        ht(&["sweep", "plan.toml", "--out", "s", "--run", id, "--quick", "--publish", publish], d)
    };
    ok(run("pub"));
    let published = d.join("pub/runs").join(id);
    assert!(published.join("model.blob").is_file());
    // A full run's result in the publish folder (as `--publish` of a full sweep leaves it).
    let result = std::fs::read_to_string(published.join("result.json")).unwrap();
    let mut full: serde_json::Value = serde_json::from_str(&result).unwrap();
    full["quick"] = serde_json::Value::Bool(false);
    let full = full.to_string();
    std::fs::write(published.join("result.json"), &full).unwrap();
    let o = run("pub");
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("full run"), "{o:?}");
    assert_eq!(std::fs::read_to_string(published.join("result.json")).unwrap(), full);
    // A corrupt blob in the run folder: refused, nothing published.
    let blob = d.join("s/runs").join(id).join("model.blob");
    let mut bytes = std::fs::read(&blob).unwrap();
    bytes[100] ^= 0xff;
    std::fs::write(&blob, bytes).unwrap();
    let o = run("pub2");
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("does not load"), "{o:?}");
    assert!(!d.join("pub2/runs").join(id).join("model.blob").exists());
}

/// The retired posture settings: a plan that sets one, a result that records one and a
/// checkpoint of a restarted attempt are refused, naming the setting and the binary that
/// still has it, before any training; the plain run in the same folder is untouched.
#[test]
fn retired_posture_settings_are_refused_wherever_they_stand() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let last = host_train::retired::LAST_BINARY;
    std::fs::write(d.join("plan.toml"), PLAN).unwrap();
    let posture =
        PLAN.replace("method = \"undelayed\"", "method = \"undelayed\"\nupright_reward = 1");
    std::fs::write(d.join("posture.toml"), posture).unwrap();
    let o = ht(&["sweep", "posture.toml", "--quick", "--out", "p"], d);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("`upright_reward`") && e.contains(last), "{e}");
    assert!(!d.join("p").exists(), "a refused plan made its sweep folder");
    // A quick plain run, then its checkpoint and result as a restarted posture run's.
    let id = "half-cheetah.da.uniform-0-10.s0";
    ok(ht(&["sweep", "plan.toml", "--quick", "--out", "s", "--run", id], d));
    let run = d.join("s/runs").join(id);
    let state_path = run.join(read(&run.join("latest")).trim()).join("state.json");
    let mut state: serde_json::Value = serde_json::from_str(&read(&state_path)).unwrap();
    state["attempt"] = serde_json::json!(1);
    std::fs::write(&state_path, state.to_string()).unwrap();
    let o = ht(&["train", "--resume", run.to_str().unwrap(), "--steps", "400"], d);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("a restarted run") && e.contains(last), "{e}");
    let result_path = run.join("result.json");
    let mut result: serde_json::Value = serde_json::from_str(&read(&result_path)).unwrap();
    result["terminate_upside_down"] = serde_json::json!(10);
    std::fs::write(&result_path, result.to_string()).unwrap();
    let o = ht(&["sweep", "plan.toml", "--quick", "--out", "s", "--collect"], d);
    assert_eq!(o.status.code(), Some(2), "{o:?}");
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("`terminate_upside_down`") && e.contains(last), "{e}");
}
