//! filter-bench runs and reports every section (a smoke run: figures are printed, never
//! asserted on time).

use std::process::Command;

#[test]
fn filter_bench_reports_the_filter_and_the_stack_baseline() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fb.json");
    let o = Command::new(env!("CARGO_BIN_EXE_filter-bench"))
        .args(["--no-qemu", "--ticks", "4", "--repeats", "1", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("Stack baseline"), "{text}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(v["host"]["rows"].as_array().unwrap().len(), 6);
    let stack = v["stack_baseline"].as_array().unwrap();
    assert_eq!(stack.len(), 2);
    for row in stack {
        // One posterior step and the actor per tick, whatever the delays.
        assert!(row["macs_per_tick"].as_f64().unwrap() > 150_000.0, "{row}");
        assert!(row["ns_per_tick"].as_f64().unwrap() > 0.0);
    }
    assert!(stack[1]["state_bytes"].as_u64() > stack[0]["state_bytes"].as_u64());
    let o = Command::new(env!("CARGO_BIN_EXE_filter-bench")).arg("--bogus").output().unwrap();
    assert_eq!(o.status.code(), Some(2));
}
