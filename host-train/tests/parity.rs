//! Host (candle) and device (filter-core) forward passes agree on the same blob: beliefs and
//! actions over 1,000 ticks of random delays (out of window, lost, duplicated, reordered).
//! Tolerance: 1e-5 max abs difference on every belief feature and action. Also the `stack`
//! baseline's stacked-input model, and int8 weights: candle runs the blob's dequantised
//! weights `scale * q` in f32, filter-core its int8 kernels, which also quantise each input
//! vector to int16; tolerance [`TOL_INT8`].

use filter_core::rng::{Stream, hash};
use filter_core::writer;
use filter_core::{ActionMode, DelayFilter, Dims, FilterConfig, Model, RefModel, Sampling, blob};
use host_train::model::{HostModel, HostSampling};
use host_train::reference::belief::HostFilter;

const TOL: f32 = 1e-5;
/// Host and device on an int8 blob: the device's int16 inputs are off by up to
/// `max|x| / 65534` per element. Measured over 1,000 ticks (random weights, probabilities):
/// 7.0e-5 on the features, 5.0e-5 on the actions; the bound leaves a factor of about 7.
const TOL_INT8: f32 = 5e-4;

fn obs_at(tau: u64) -> [f32; 17] {
    let mut o = [0f32; 17];
    for (i, v) in o.iter_mut().enumerate() {
        *v = ((tau as f32) * 0.05 * (1.0 + i as f32 * 0.2)).sin() * (1.0 + i as f32 * 0.3);
    }
    o
}

fn parity(ticks: u64, device_mode: Sampling, host_mode: HostSampling) -> (f32, f32) {
    parity_with(ticks, device_mode, host_mode, blob::Encoding::F32, TOL)
}

fn parity_with(
    ticks: u64,
    device_mode: Sampling,
    host_mode: HostSampling,
    weights: blob::Encoding,
    tol: f32,
) -> (f32, f32) {
    let mut buf = vec![0u8; 1 << 20];
    let (dims, input) = (Dims::of::<RefModel>(), filter_core::Input::Frames);
    let n =
        writer::write_random_blob_as(&mut buf, dims, input, 5, true, "parity", weights).unwrap();
    let bytes = &buf[..n];
    let device = Model::<RefModel>::from_blob(bytes).unwrap();
    let host = HostModel::from_blob(bytes, 0).unwrap();
    let mut df = DelayFilter::<RefModel, 10, 1>::new(
        &device,
        FilterConfig { sampling: device_mode, ..FilterConfig::default() },
    );
    let mut hf = HostFilter::new(&host, 10, host_mode);
    let (mut worst_feat, mut worst_act) = (0f32, 0f32);
    for t in 0..ticks {
        // Frame tau arrives at tau + d, d uniform on 0..=12 (11, 12 past the window), 5% lost,
        // some twice; arrival order within a tick by hash.
        let mut arrivals: Vec<u64> = (t.saturating_sub(13)..=t)
            .filter(|tau| {
                let h = hash(1, Stream::User, *tau, 0, 0);
                let d = (h >> 8) % 13;
                h % 100 >= 5 && (tau + d == t || (h.is_multiple_of(7) && tau + d + 1 == t))
            })
            .collect();
        arrivals.sort_by_key(|tau| hash(2, Stream::User, *tau, t as u32, 0));
        for tau in arrivals {
            let o = obs_at(tau);
            let used_device = matches!(df.receive(tau, &o), Ok(filter_core::Receipt::Accepted));
            let used_host = hf.receive(tau, &o).unwrap();
            assert_eq!(used_device, used_host, "tick {t}: frame {tau} acceptance differs");
        }
        let feat_d = df.features();
        let hb = hf.belief().unwrap();
        let feat_h: Vec<f32> =
            host.features(&hb).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(feat_d.as_slice().len(), feat_h.len(), "feature sizes");
        for (a, b) in feat_d.as_slice().iter().zip(&feat_h) {
            worst_feat = worst_feat.max((a - b).abs());
        }
        let act_d = device.act(&feat_d, ActionMode::Mean, t);
        let (mean_h, _) = host.actor(&host.features(&hb).unwrap()).unwrap();
        let act_h: Vec<f32> = mean_h.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(act_d.as_slice().len(), act_h.len(), "action sizes");
        for (a, b) in act_d.as_slice().iter().zip(&act_h) {
            worst_act = worst_act.max((a - b).abs());
        }
        assert!(
            worst_feat <= tol && worst_act <= tol,
            "tick {t}: feature diff {worst_feat}, action diff {worst_act}"
        );
        df.advance(act_d.as_slice()).unwrap();
        hf.advance(act_d.as_slice()).unwrap();
    }
    (worst_feat, worst_act)
}

#[test]
fn beliefs_and_actions_agree_over_1000_ticks_probabilities() {
    let (f, a) = parity(1000, Sampling::Probs, HostSampling::Probs);
    eprintln!("probabilities: max |feature diff| {f:e}, max |action diff| {a:e}");
}

#[test]
fn int8_blob_beliefs_and_actions_agree_over_1000_ticks() {
    let int8 = blob::Encoding::Int8Rows;
    let (f, a) = parity_with(1000, Sampling::Probs, HostSampling::Probs, int8, TOL_INT8);
    eprintln!("int8 probabilities: max |feature diff| {f:e}, max |action diff| {a:e}");
    // The device really ran int8 kernels: not the f32 numbers.
    assert!(f > TOL || a > TOL, "int8 inputs quantised yet equal to f32 within 1e-5?");
}

#[test]
fn beliefs_and_actions_agree_with_one_hot_modes() {
    let (f, a) = parity(300, Sampling::Mode, HostSampling::Mode);
    eprintln!("mode: max |feature diff| {f:e}, max |action diff| {a:e}");
}

#[test]
fn export_round_trips_the_blob() {
    let mut buf = vec![0u8; 1 << 20];
    let n = writer::write_random_blob(&mut buf, Dims::of::<RefModel>(), 9, true, "rt").unwrap();
    let host = HostModel::from_blob(&buf[..n], 0).unwrap();
    let provenance = filter_core::blob::Provenance {
        task: "none",
        delay: "none",
        method: "random-init",
        seed: 9,
        commit: "rt",
        env_steps: 0,
        random_init: true,
    };
    let again = host.to_blob(provenance, None).unwrap();
    assert_eq!(again, buf[..n].to_vec(), "import then export reproduces the blob byte for byte");
}

/// The `stack` baseline: filter-core's `FrameStack` into a zero-window filter against the
/// candle model fed the same stacked vectors; and a stack blob round-trips (input kind too).
#[test]
fn stacked_input_models_agree_and_round_trip() {
    use filter_core::{FrameStack, Input};
    use firmware_sim::models::Stack17x6W11;
    let dims = Dims::of::<Stack17x6W11>();
    let mut buf = vec![0u8; 2 << 20];
    let input = Input::Stack { window: 11 };
    let n = writer::write_random_blob_with_input(&mut buf, dims, input, 6, true, "p").unwrap();
    let bytes = &buf[..n];
    let device = Model::<Stack17x6W11>::from_blob(bytes).unwrap();
    let host = HostModel::from_blob(bytes, 0).unwrap();
    assert_eq!(host.input, input);
    let mut stack = FrameStack::<Stack17x6W11, 11>::new();
    let config = FilterConfig { sampling: Sampling::Probs, ..FilterConfig::default() };
    let mut df = DelayFilter::<Stack17x6W11, 0, 1>::new(&device, config);
    let mut hf = HostFilter::new(&host, 0, HostSampling::Probs);
    let mut worst = 0f32;
    for t in 0..300u64 {
        for tau in t.saturating_sub(12)..=t {
            let h = hash(3, Stream::User, tau, 0, 0);
            if h % 100 >= 5 && tau + (h >> 8) % 13 == t {
                let _ = stack.receive(tau, &obs_at(tau));
            }
        }
        df.receive(t, stack.stacked()).unwrap();
        assert!(hf.receive(t, stack.stacked()).unwrap());
        let feat_d = df.features();
        let hb = hf.belief().unwrap();
        let feat_h: Vec<f32> =
            host.features(&hb).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let act_d = device.act(&feat_d, ActionMode::Mean, t);
        let (mean_h, _) = host.actor(&host.features(&hb).unwrap()).unwrap();
        let act_h: Vec<f32> = mean_h.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(feat_d.as_slice().len(), feat_h.len(), "feature sizes");
        assert_eq!(act_d.as_slice().len(), act_h.len(), "action sizes");
        for (a, b) in
            feat_d.as_slice().iter().zip(&feat_h).chain(act_d.as_slice().iter().zip(&act_h))
        {
            worst = worst.max((a - b).abs());
        }
        assert!(worst <= TOL, "tick {t}: diff {worst}");
        df.advance(act_d.as_slice()).unwrap();
        hf.advance(act_d.as_slice()).unwrap();
        stack.advance().unwrap();
    }
    eprintln!("stack: max |feature or action diff| over 300 ticks {worst:e}");
    let provenance = filter_core::blob::Provenance {
        task: "none",
        delay: "none",
        method: "random-init",
        seed: 6,
        commit: "p",
        env_steps: 0,
        random_init: true,
    };
    assert_eq!(host.to_blob(provenance, None).unwrap(), bytes.to_vec());
}
