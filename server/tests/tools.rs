//! `eval`, `bench` and rollout samples through the real command line, the shipped model and ONNX
//! Runtime.

mod common;

use common::{data, repo, tempdir};
use std::process::Command;

fn server() -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_touchwalker-server"));
    command.current_dir(repo());
    command
}

fn sidecar() -> serde_json::Value {
    let bytes = std::fs::read(repo().join("models/motionnet.json")).expect("the shipped sidecar");
    serde_json::from_slice(&bytes).expect("the sidecar is JSON")
}

#[test]
fn eval_on_held_out_clips_prints_the_table_and_writes_json_and_plots() {
    let held: Vec<String> = sidecar()["data"]["validation_files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_owned())
        .filter(|n| n.contains("walk_") || n.contains("run_"))
        .take(2)
        .collect();
    assert_eq!(held.len(), 2, "the sidecar lists validation files");
    let input = tempdir("eval-input");
    for name in &held {
        std::fs::copy(data(name), input.join(name)).unwrap();
    }
    // A clip the model trained on is left out by `--split validation`.
    std::fs::copy(data("dataset-1_walk_normal_001.bvh.gz"), input.join("dataset-1_walk_normal_001.bvh.gz")).unwrap();
    let out_dir = tempdir("eval-out");
    let out = server()
        .args(["eval", "--split", "validation", "--bvh"])
        .arg(&input)
        .arg("--json")
        .arg(out_dir.join("eval.json"))
        .arg("--plots")
        .arg(out_dir.join("plots"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    for header in ["FCPE cm", "FCTE %", "MPJPE cm", "FS cm/fr", "overall", "paper (full)"] {
        assert!(stdout.contains(header), "table lacks `{header}`: {stdout}");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("eval.json")).unwrap()).unwrap();
    assert_eq!(report["clips"].as_array().unwrap().len(), 2, "only the held-out clips are evaluated");
    for key in ["fcpe_cm", "fcte_pct", "mpjpe_cm", "fs_cm"] {
        let value = report["overall"][key].as_f64().unwrap();
        assert!(value.is_finite() && value >= 0.0, "{key} = {value}");
    }
    // The shipped model keeps stance feet close to where the input puts them.
    assert!(report["overall"]["fcpe_cm"].as_f64().unwrap() < 10.0, "{}", report["overall"]);
    for name in &held {
        let stem = name.trim_end_matches(".bvh.gz");
        for kind in ["feet", "contacts"] {
            let svg = std::fs::read_to_string(out_dir.join("plots").join(format!("{stem}.{kind}.svg"))).unwrap();
            assert!(svg.starts_with("<svg") && (svg.contains("polyline") || svg.contains("<rect")), "{kind} plot");
        }
    }
}

#[test]
fn bench_prints_a_table_per_session_count() {
    let out = server().args(["bench", "--sessions", "1", "3", "--frames", "3"]).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("MotionNet step benchmark on") && stdout.contains("median µs"), "{stdout}");
    let rows: Vec<&str> = stdout.lines().filter(|l| l.trim_start().starts_with(['1', '3'])).collect();
    assert_eq!(rows.len(), 2, "{stdout}");
}

#[test]
fn rollout_samples_start_at_the_clip_and_come_from_the_models_own_history() {
    let out_dir = tempdir("rollout");
    let out = server()
        .args(["dataset", "build", "--rollout-model", "models/motionnet.onnx", "--bvh"])
        .arg(data("dataset-2_walk_normal_001.bvh.gz"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("manifest.json")).unwrap()).unwrap();
    let clips = manifest["clips"].as_array().unwrap();
    assert_eq!(clips.len(), 2);
    assert_eq!((clips[0]["rollout"].as_bool(), clips[1]["rollout"].as_bool()), (Some(false), Some(true)));
    let n = clips[0]["samples"].as_u64().unwrap() as usize;
    assert_eq!(clips[1]["samples"].as_u64().unwrap() as usize, n);
    // Read x back from the safetensors file: [2n, 1220] f32 after the header.
    let bytes = std::fs::read(out_dir.join("dataset.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let width = 1220;
    let row = |i: usize| -> Vec<f32> {
        let start = 8 + header_len + i * width * 4;
        bytes[start..start + width * 4].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
    };
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(max_diff(&row(0), &row(n)) < 1e-5, "the rollout starts from the clip's own history");
    assert!(max_diff(&row(n / 2), &row(n + n / 2)) > 1e-3, "later rollout inputs are the model's own");
}

#[test]
fn eval_traces_replays_the_shipped_traces_and_reports_following_resting_and_lifting() {
    let input = tempdir("eval-traces-input");
    for name in ["walk-front-1.0", "walk-left-1.0", "rest", "walk-then-lift"] {
        let file = format!("{name}.jsonl");
        std::fs::copy(repo().join("docs/examples/traces").join(&file), input.join(&file)).unwrap();
    }
    let out_dir = tempdir("eval-traces-out");
    let out = server()
        .args(["eval", "--traces"])
        .arg(&input)
        .arg("--json")
        .arg(out_dir.join("traces.json"))
        .arg("--plot")
        .arg(out_dir.join("plots"))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
    for header in ["dir err°", "speed", "FCPE cm", "rest cm/s", "lift cm/s", "follow fr", "overall", "targets"] {
        assert!(stdout.contains(header), "table lacks `{header}`: {stdout}");
    }
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("traces.json")).unwrap()).unwrap();
    let traces = report["traces"].as_array().unwrap();
    assert_eq!(traces.len(), 4);
    let trace = |name: &str| traces.iter().find(|t| t["name"] == name).unwrap();
    let kinds = |name: &str| -> Vec<String> {
        trace(name)["segments"].as_array().unwrap().iter().map(|s| s["kind"].as_str().unwrap().to_owned()).collect()
    };
    assert_eq!(kinds("walk-front-1.0"), ["moving"]);
    assert_eq!(kinds("rest"), ["resting"]);
    assert_eq!(kinds("walk-then-lift"), ["moving", "lifted"]);
    let forward = &trace("walk-front-1.0")["segments"][0];
    let asked = forward["asked_m_per_s"].as_array().unwrap();
    assert!((asked[1].as_f64().unwrap() - 1.0).abs() < 0.05, "the fingers ask 1 m/s forward: {forward}");
    // Forward walking is what the shipped model already does well.
    assert!(forward["direction_error_deg"].as_f64().unwrap() < 10.0, "{forward}");
    assert!((0.8..1.2).contains(&forward["speed_ratio"].as_f64().unwrap()), "{forward}");
    // With foot locking and the standing rule (the runtime's defaults) side steps go sideways,
    // still fingers hold the avatar still and a lifted hand stops it.
    let side = &trace("walk-left-1.0")["segments"][0];
    assert!(side["direction_error_deg"].as_f64().unwrap() < 10.0, "{side}");
    assert!((0.8..1.2).contains(&side["speed_ratio"].as_f64().unwrap()), "{side}");
    assert!(trace("rest")["segments"][0]["creep_cm_per_s"].as_f64().unwrap() < 2.0);
    assert!(trace("walk-then-lift")["segments"][1]["creep_cm_per_s"].as_f64().unwrap() < 2.0);
    assert!(report["runtime"].as_str().unwrap().contains("foot lock 1"), "{}", report["runtime"]);
    for name in ["walk-left-1.0.path.svg", "walk-left-1.0.speed.svg", "velocities.svg"] {
        let svg = std::fs::read_to_string(out_dir.join("plots").join(name)).unwrap();
        assert!(svg.starts_with("<svg") && (svg.contains("polyline") || svg.contains("<circle")), "{name}");
    }
}

#[test]
fn eval_traces_without_the_corrections_shows_the_model_alone() {
    let input = tempdir("eval-traces-model-only");
    std::fs::copy(repo().join("docs/examples/traces/walk-left-1.0.jsonl"), input.join("walk-left-1.0.jsonl")).unwrap();
    let out_dir = tempdir("eval-traces-model-only-out");
    let out = server()
        .args(["eval", "--foot-lock", "0", "--no-stand", "--traces"])
        .arg(&input)
        .arg("--json")
        .arg(out_dir.join("t.json"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("t.json")).unwrap()).unwrap();
    let side = &report["traces"][0]["segments"][0];
    assert!(side["direction_error_deg"].as_f64().unwrap() > 20.0, "the model alone walks mostly forward: {side}");
    let out = server().args(["eval", "--foot-lock", "1.5", "--traces"]).arg(&input).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("--foot-lock must be between 0 and 1"), "{out:?}");
}

#[test]
fn eval_traces_names_a_bad_trace_and_its_line() {
    let input = tempdir("eval-traces-bad");
    std::fs::write(input.join("bad.jsonl"), "{\"t\": 0.0, \"touches\": []}\n{\"t\": 0.0, \"touches\": []}\n").unwrap();
    let out = server().args(["eval", "--traces"]).arg(&input).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains("bad.jsonl") && stderr.contains("line 2"), "{stderr}");
    let out = server().args(["eval", "--traces"]).arg(input.join("missing")).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("no such trace file"), "{:?}", out);
}
