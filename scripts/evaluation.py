"""What the evaluation scripts share (`scripts/ship-check.py`,
`results/posture/large-seeds-flipend/second-seed.py`): a blob's CRC as `host-train inspect` reads it,
and one `firmware-sim run` evaluation whose summary.json is reused when it is of the same blob,
delay, seed, episode count and action choice, so a stopped script continues where it stopped.

Run from the repository root after `cargo build --release` (the binaries in target/release/)."""
import json, os, subprocess, sys

# The delays a policy is judged on: the training's U{0,10} and firmware-sim's default CAN preset.
UNIFORM_0_10 = "uniform:0:10"
CAN_PRESET = "can:125k:load=0.8:offset=0.25:ber=2e-5"
# An episode counts as upside down past this share of its ticks
# (firmware_sim::summary::MOSTLY_UPSIDE_DOWN).
MOSTLY_UPSIDE_DOWN = 0.5


def run(cmd):
    """Runs a command, echoed to stderr, its output to stderr too (the scripts' tables are
    their stdout); a failure ends the script (non-zero exit)."""
    print("+ " + " ".join(cmd), file=sys.stderr, flush=True)
    subprocess.run(cmd, check=True, stdout=sys.stderr)


def header(blob):
    """`host-train inspect`'s first line: size, format, crc, weight type."""
    out = subprocess.run(["target/release/host-train", "inspect", blob], check=True,
                         capture_output=True, text=True).stdout
    return out.splitlines()[0]


def crc(blob):
    """The blob's CRC as its header states it (the summaries record the same)."""
    words = header(blob).replace(",", " ").split()
    return words[words.index("crc") + 1]


def evaluate(blob, blob_crc, delay, seed, episodes, folder, keep_steps=True,
             sample_actions=False):
    """`firmware-sim run` of BLOB on DELAY (a `--delay` spec), eval seed SEED, EPISODES
    episodes, into FOLDER; returns its summary.json. A summary already in FOLDER of this very
    run (blob CRC, delay, seed, episode count, action choice) is returned as it is.
    keep_steps=False drops the per-tick steps.csv (2.4 MB for 20 episodes); sample_actions
    acts on samples of the actor (`--sample-actions`) instead of its mean."""
    summary = os.path.join(folder, "summary.json")
    if os.path.exists(summary):
        s = json.load(open(summary))
        if (s["model"]["crc"] == blob_crc and s["delay"] == delay and s["seed"] == seed
                and len(s["episodes"]) == episodes
                and s.get("sample_actions", False) == sample_actions):
            return s
    run(["target/release/firmware-sim", "run", "--model", blob, "--delay", delay,
         "--episodes", str(episodes), "--seed", str(seed), "--out", folder, "--quiet"]
        + (["--sample-actions"] if sample_actions else []))
    if not keep_steps:
        os.remove(os.path.join(folder, "steps.csv"))
    return json.load(open(summary))


def upside_down_episodes(summary):
    """How many of the summary's episodes were mostly upside down; None when the task has no
    posture measure (the summaries then record none)."""
    ups = [e.get("upside_down") for e in summary["episodes"]]
    return None if None in ups else sum(u > MOSTLY_UPSIDE_DOWN for u in ups)


def check_episodes(episodes):
    """Refuses evaluations too short to tell a result from noise."""
    if episodes < 10:
        sys.exit("--episodes: at least 10 (fewer let the noise pass for a result)")
