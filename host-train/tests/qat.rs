//! Quantisation-aware training (`train --qat`): the rounding the updates see is exactly the
//! int8 export's, a run fine-tuned from an f32 checkpoint trains differently from its f32
//! continuation and ships an int8 blob that says so, and a quantisation-aware run resumes
//! exactly.

use filter_core::blob::{Encoding, TENSOR_NAMES, is_weight_matrix};
use filter_core::{Dims, RefModel, Weights};
use host_train::engine;
use host_train::model::HostModel;
use std::path::Path;
use std::process::{Command, Output};

fn ht(args: &[&str], dir: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_host-train")).args(args).current_dir(dir).output().unwrap()
}

fn ok(o: &Output) {
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn provenance() -> filter_core::blob::Provenance<'static> {
    filter_core::blob::Provenance {
        task: "half-cheetah",
        delay: "uniform:0:10",
        method: "da",
        seed: 5,
        commit: "test",
        env_steps: 0,
        random_init: false,
    }
}

/// The values an update sees under `--qat` are the values `export --weights int8` stores,
/// bit for bit, tensor by tensor; vectors and training-only tensors are not touched.
#[test]
fn the_updates_rounding_is_the_int8_exports_rounding() {
    let model = HostModel::random(Dims::of::<RefModel>(), 5).unwrap();
    let before = engine::snapshot(&model).unwrap();
    let mut rounded = before.clone();
    engine::round_device_matrices_to_int8(&mut rounded).unwrap();
    let f32_blob = model.to_blob(provenance(), None).unwrap();
    let int8_blob = HostModel::reencode_blob(&f32_blob, Encoding::Int8Rows, true).unwrap();
    let stored = Weights::parse(&int8_blob).unwrap();
    assert_eq!(stored.encoding, Encoding::Int8Rows);
    let mut changed = 0;
    for (idx, (r, b)) in rounded.iter().zip(&before).enumerate() {
        if idx >= TENSOR_NAMES.len() || !is_weight_matrix(idx) {
            assert_eq!(r.data, b.data, "tensor {idx} is not a device matrix: left alone");
            continue;
        }
        let t = stored.tensor(idx);
        for (k, v) in r.data.iter().enumerate() {
            assert_eq!(v.to_bits(), t.get(k).to_bits(), "{} element {k}", TENSOR_NAMES[idx]);
        }
        changed += r.data.iter().zip(&b.data).filter(|(x, y)| x != y).count();
    }
    assert!(changed > 1000, "rounding changed only {changed} weights");
    // A diverged weight is refused, naming its tensor.
    let gru = TENSOR_NAMES.iter().position(|n| *n == "gru.w").unwrap();
    rounded[gru].data[3] = f32::NAN;
    let e = engine::round_device_matrices_to_int8(&mut rounded).unwrap_err();
    assert!(matches!(e, host_train::TrainError::BadBlob(_)), "{e:?}");
    assert!(e.to_string().starts_with("gru.w: "), "{e}");
}

/// `--resume RUN --qat` fine-tunes an f32 run: the result is an int8 blob whose header says
/// from which step, different from the f32 continuation's int8 export (the updates saw the
/// rounded weights), and it runs in firmware-sim.
#[test]
fn a_run_fine_tuned_quantisation_aware_differs_and_ships_int8() {
    let dir = tempfile::tempdir().unwrap();
    let read = |p: &str| std::fs::read(dir.path().join(p)).unwrap();
    ok(&ht(&["train", "--quick", "--seed", "2", "--steps", "100", "--out", "f"], dir.path()));
    let copy = Command::new("cp").args(["-r", "f", "q"]).current_dir(dir.path()).status();
    assert!(copy.unwrap().success());
    ok(&ht(&["train", "--resume", "f", "--steps", "200"], dir.path()));
    ok(&ht(&["train", "--resume", "q", "--steps", "200", "--qat"], dir.path()));
    let qat = read("q/model.blob");
    let w = Weights::parse(&qat).unwrap();
    assert_eq!(w.encoding, Encoding::Int8Rows);
    assert_eq!(w.provenance.env_steps, 200);
    let learner = w.learner.unwrap().to_string();
    assert!(
        learner.ends_with("; quantisation-aware (int8 rows, straight-through) from env step 100"),
        "{learner}"
    );
    let ptq = HostModel::reencode_blob(&read("f/model.blob"), Encoding::Int8Rows, true).unwrap();
    let ptq = Weights::parse(&ptq).unwrap();
    let differ = (0..TENSOR_NAMES.len())
        .filter(|&i| is_weight_matrix(i))
        .any(|i| ptq.tensor(i).iter().zip(w.tensor(i).iter()).any(|(a, b)| a != b));
    assert!(differ, "the quantisation-aware updates changed nothing");
    let cfg =
        firmware_sim::closed_loop::RunConfig::new("half-cheetah", "uniform:0:10", 10).unwrap();
    let cfg = firmware_sim::closed_loop::RunConfig { time_limit: Some(50), ..cfg };
    let (summary, rows) = firmware_sim::closed_loop::run(&qat, &cfg).unwrap();
    assert_eq!(rows.len(), 50);
    assert!(summary.mean_return.is_finite());
}

/// A quantisation-aware run from the start, interrupted and resumed, equals an uninterrupted
/// one (the setting is in the checkpoint, so `--resume` needs no `--qat`).
#[test]
fn a_quantisation_aware_run_resumes_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let read = |p: &str| std::fs::read(dir.path().join(p)).unwrap();
    let args = ["train", "--quick", "--qat", "--seed", "6"];
    ok(&ht(&[&args[..], &["--steps", "200", "--out", "a"]].concat(), dir.path()));
    ok(&ht(&[&args[..], &["--steps", "100", "--out", "b"]].concat(), dir.path()));
    ok(&ht(&["train", "--resume", "b", "--steps", "200"], dir.path()));
    assert_eq!(read("a/model.blob"), read("b/model.blob"));
    assert_eq!(read("a/metrics.csv"), read("b/metrics.csv"));
    let w = Weights::parse(&read("a/model.blob")).unwrap().learner.unwrap().to_string();
    assert!(w.ends_with("from env step 0"), "{w}");
}
