//! Settings that no longer exist, and the refusal of files that still carry them.
//!
//! The posture aids (HalfCheetah's training episodes ended, penalised, rewarded or charged
//! for the torso upside down, a last step for them, and the restart gate that started a run
//! over with another seed) were built and screened, and none lifted every seed above the
//! target (docs/results.md, "The seeds and the posture remedies"); neither the shipped model
//! nor any default used one, so they were retired with their module. Their plans, result
//! files and checkpoints stay in the repository as files; the last binary that had them,
//! [`LAST_BINARY`], re-runs or re-collects them. A plan, result or checkpoint that still names
//! one is refused here, naming the setting and that commit, rather than trained or read as if
//! the setting were not there. The `256-unit` model size ([`MODEL_SIZES`]) went the same way.

/// The retired settings, as plans, `result.json` and checkpoints spelled them.
pub const POSTURE_KEYS: &[&str] = &[
    "truncate_upside_down",
    "terminate_upside_down",
    "upside_down_penalty",
    "upright_reward",
    "turn_over_cost",
    "upside_down_until",
    "restart_upside_down_at",
    "restart_upside_down_share",
    "restart_attempts",
    "restart_first_attempt",
];

/// Retired model sizes (`--model`, a plan's `model`): `256-unit` (deter 256, 16 x 16
/// latents, 256 hidden units, too large for the device) trained only to see what size buys;
/// the larger device model answered that and ships, and its compiled closed loop made way
/// for the larger model without velocities. host-train's bench still times that size.
pub const MODEL_SIZES: &[&str] = &["256-unit"];

/// The last commit whose `host-train` has the posture settings and the `256-unit` size.
pub const LAST_BINARY: &str = "79a98fb";

/// What a file that names a retired setting is told.
fn refusal(key: &str, what: &str) -> String {
    format!(
        "{what} sets `{key}`, a posture setting retired with the rest (none lifted every seed; docs/results.md); the binary of commit {LAST_BINARY} still runs and collects it (git worktree add ../old {LAST_BINARY})"
    )
}

/// What a file that names a retired model size is told.
fn size_refusal(size: &str, what: &str) -> String {
    format!(
        "{what} sets `model = \"{size}\"`, a retired model size (--model large is the larger one); the binary of commit {LAST_BINARY} still trains and collects it (git worktree add ../old {LAST_BINARY})"
    )
}

/// Refuses a plan that sets a retired setting in any of its tables.
pub fn check_toml(plan: &toml::Table) -> Result<(), String> {
    // `path`: the table's dotted name (empty at the top); `array`: an array-of-tables item.
    fn walk(t: &toml::Table, path: &str, array: bool) -> Result<(), String> {
        for (k, v) in t {
            let table = || match (path.is_empty(), array) {
                (true, _) => "top level".to_string(),
                (false, true) => format!("[[{path}]]"),
                (false, false) => format!("[{path}]"),
            };
            if POSTURE_KEYS.contains(&k.as_str()) {
                return Err(refusal(k, &format!("the plan's {}", table())));
            }
            if let (true, Some(size)) = (k == "model", v.as_str())
                && MODEL_SIZES.contains(&size)
            {
                return Err(size_refusal(size, &format!("the plan's {}", table())));
            }
            let inner = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
            match v {
                toml::Value::Table(sub) => walk(sub, &inner, false)?,
                toml::Value::Array(items) => {
                    for item in items {
                        if let toml::Value::Table(sub) = item {
                            walk(sub, &inner, true)?;
                        }
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }
    walk(plan, "", false)
}

/// Refuses a run's settings (a `result.json`, a checkpoint's config) that name a retired
/// setting, or an attempt the retired restart gate made (`restarts`, `attempt` above 0).
pub fn check_json(settings: &serde_json::Value, what: &str) -> Result<(), String> {
    let Some(map) = settings.as_object() else {
        return Ok(());
    };
    if let Some(key) = POSTURE_KEYS.iter().find(|k| map.contains_key(**k)) {
        return Err(refusal(key, what));
    }
    if let Some(size) =
        map.get("model").and_then(|m| m.as_str()).filter(|m| MODEL_SIZES.contains(m))
    {
        return Err(size_refusal(size, what));
    }
    let restarted = map.get("restarts").and_then(|r| r.as_array()).is_some_and(|r| !r.is_empty())
        || map.get("attempt").and_then(|a| a.as_u64()).is_some_and(|a| a > 0);
    if restarted {
        return Err(refusal("restart_upside_down_at", &format!("{what} (a restarted run)")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_retired_key_is_refused_where_it_stands_and_others_pass() {
        for key in POSTURE_KEYS {
            let plan: toml::Table =
                format!("name = \"x\"\n[[part]]\nname = \"p\"\n[[part.cell]]\n{key} = 1\n")
                    .parse()
                    .unwrap();
            let e = check_toml(&plan).unwrap_err();
            assert!(e.contains("[[part.cell]]") && e.contains(LAST_BINARY), "{e}");
            let json = serde_json::json!({ "seed": 0, *key: 1 });
            assert!(check_json(&json, "result.json").unwrap_err().contains(key));
        }
        let wide: toml::Table =
            "name = \"x\"\n[[part]]\nname = \"p\"\nmodel = \"256-unit\"\n".parse().unwrap();
        let e = check_toml(&wide).unwrap_err();
        assert!(e.contains("[[part]]") && e.contains("retired model size"), "{e}");
        let e = check_json(&serde_json::json!({ "model": "256-unit" }), "result.json").unwrap_err();
        assert!(e.contains("retired model size"), "{e}");
        assert!(check_json(&serde_json::json!({ "model": "large" }), "r").is_ok());
        let plain: toml::Table = "name = \"x\"\n[[part]]\nname = \"p\"\n".parse().unwrap();
        assert!(check_toml(&plain).is_ok());
        assert!(check_json(&serde_json::json!({ "seed": 0, "restarts": [] }), "r").is_ok());
        assert!(check_json(&serde_json::json!({ "attempt": 0 }), "r").is_ok());
        let e = check_json(&serde_json::json!({ "attempt": 2 }), "the checkpoint").unwrap_err();
        assert!(e.contains("a restarted run"), "{e}");
        let e = check_json(&serde_json::json!({ "restarts": [{}] }), "result.json").unwrap_err();
        assert!(e.contains("a restarted run"), "{e}");
    }
}
