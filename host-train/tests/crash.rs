//! Crash safety: a quick run killed at every rename it makes (every point where its files
//! change, `DA_KILL_AT_RENAME`), then resumed, ends byte-equal to an uninterrupted run, for
//! `memoryless` and `da`; and resuming a finished run changes nothing.

use std::path::Path;
use std::process::{Command, Output};

fn ht(args: &[&str], dir: &Path, kill_at: Option<u64>) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_host-train"));
    cmd.args(args).current_dir(dir).env_remove("DA_KILL_AT_RENAME");
    if let Some(k) = kill_at {
        cmd.env("DA_KILL_AT_RENAME", k.to_string());
    }
    cmd.output().unwrap()
}

fn err(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn outputs(run: &Path) -> (Vec<u8>, Vec<u8>) {
    (
        std::fs::read(run.join("model.blob")).unwrap(),
        std::fs::read(run.join("metrics.csv")).unwrap(),
    )
}

fn train_args<'a>(method: &'a str, out: &'a str) -> Vec<&'a str> {
    vec!["train", "--quick", "--method", method, "--out", out, "--seed", "4", "--steps", "200"]
}

#[test]
fn a_kill_at_every_rename_resumes_to_the_same_run() {
    for method in ["memoryless", "da"] {
        let dir = tempfile::tempdir().unwrap();
        let o = ht(&train_args(method, "reference"), dir.path(), None);
        assert!(o.status.success(), "{}", err(&o));
        let want = outputs(&dir.path().join("reference"));
        let mut points = 0;
        for k in 1u64.. {
            let out = format!("killed-{k}");
            let o = ht(&train_args(method, &out), dir.path(), Some(k));
            if o.status.success() {
                // The run made fewer than k renames: every point has been tried.
                break;
            }
            assert!(
                o.status.code().is_none(),
                "{method} k={k}: aborted, not an error: {}",
                err(&o)
            );
            points += 1;
            let run = dir.path().join(&out);
            let o = ht(&["train", "--resume", &out], dir.path(), None);
            if !o.status.success() {
                // Killed before the first checkpoint: nothing to resume, which it says.
                assert!(err(&o).contains("no checkpoint"), "{method} k={k}: {}", err(&o));
                assert!(!run.join("latest").exists());
                let o = ht(&train_args(method, &out), dir.path(), None);
                assert!(o.status.success(), "{}", err(&o));
            }
            assert_eq!(outputs(&run), want, "{method}: killed at rename {k}, then resumed");
            let stale: Vec<String> = std::fs::read_dir(&run)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .filter(|n| n.ends_with(".tmp"))
                .collect();
            assert!(stale.is_empty(), "{method} k={k}: temporaries left: {stale:?}");
            assert!(k < 200, "runaway");
        }
        // Three checkpoints of (folder, latest) plus four outputs each, at least.
        assert!(points >= 12, "{method}: only {points} kill points");
        // Resuming the finished run changes nothing.
        let o = ht(&["train", "--resume", "reference"], dir.path(), None);
        assert!(o.status.success(), "{}", err(&o));
        assert_eq!(outputs(&dir.path().join("reference")), want);
    }
}
