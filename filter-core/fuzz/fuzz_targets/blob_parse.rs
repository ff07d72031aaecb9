//! Arbitrary bytes into the blob loader (and, when the CRC is made valid, past it): it must
//! return an error or a model, never panic; a model that loads runs a posterior step, the
//! actor and the decoder on the fuzzed weights (f32 or int8 kernels).
#![no_main]
use filter_core::{
    ActionMode, Dims, Latent, Model, Sampling, StepKey, Weights, blob, crc32::crc32,
};
use libfuzzer_sys::fuzz_target;

filter_core::model_dims! {
    /// Small fuzz model.
    pub struct Small { obs: 3, act: 2, deter: 6, groups: 2, classes: 3, hidden: 5 }
}

fn run(model: &Model<'_, Small>) {
    let key = StepKey { seed: 1, tick: 0, particle: 0 };
    let prev = Latent::<Small>::ZERO;
    let next = model.step(&prev, &[0.5, -1.0], Some(&[1.0, -2.0, 3.0]), Sampling::Sample, key);
    let feat = model.features(&[next]);
    let _ = model.act(&feat, ActionMode::Sample { seed: 3 }, 0);
    let _ = model.decode(&feat);
}

fuzz_target!(|data: &[u8]| {
    let _ = Weights::parse(data);
    if let Ok(m) = Model::<Small>::from_blob(data) {
        run(&m);
    }
    // Also with a valid preamble and CRC, so the header and table parsers see the input;
    // the second byte picks the format version, so every version's header parser does.
    let mut b = Vec::with_capacity(data.len() + 20);
    b.extend_from_slice(&blob::MAGIC);
    let version = 1 + u16::from(data.get(1).copied().unwrap_or(0)) % blob::FORMAT_VERSION;
    b.extend_from_slice(&version.to_le_bytes());
    b.extend_from_slice(&0u16.to_le_bytes());
    let hl = data.first().copied().unwrap_or(0) as u32 * 4;
    b.extend_from_slice(&hl.to_le_bytes());
    b.extend_from_slice(&((16 + data.len() + 4) as u32).to_le_bytes());
    b.extend_from_slice(data);
    let crc = crc32(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    let _ = Weights::parse(&b);
    if let Ok(m) = Model::<Small>::from_blob(&b) {
        run(&m);
    }
    let _ = Dims::of::<Small>();
});
