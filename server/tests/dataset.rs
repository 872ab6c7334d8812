//! `dataset build` and BVH errors through the real command line.

mod common;

use common::{data, tempdir};
use std::process::Command;

fn server() -> Command {
    Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
}

#[test]
fn build_skips_a_broken_clip_reports_why_and_is_byte_identical() {
    let input = tempdir("input");
    for name in ["dataset-1_walk-left_normal_001.bvh.gz", "dataset-2_walk-turn-right_normal_001.bvh.gz"] {
        std::fs::copy(data(name), input.join(name)).unwrap();
    }
    std::fs::write(input.join("broken.bvh"), "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 3\nFrame Time: 0.0333\n1 2 3\n4 5\n").unwrap();
    let mut outputs = Vec::new();
    for run in 0..2 {
        let out_dir = tempdir(&format!("out{run}"));
        let out = server()
            .args(["dataset", "build", "--profile", "bandai", "--mirror", "--bvh"])
            .arg(&input)
            .arg("--out")
            .arg(&out_dir)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{stdout}{}", String::from_utf8_lossy(&out.stderr));
        assert!(stdout.contains("4 clips"), "{stdout}");
        assert!(stdout.contains("broken.bvh:11: expected 3 values on this frame line, found 2"), "{stdout}");
        assert!(
            stdout.contains("walk-left 1") && stdout.contains("walk-right 1"),
            "mirrored side steps swap labels: {stdout}"
        );
        let manifest: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out_dir.join("manifest.json")).unwrap()).unwrap();
        assert_eq!(manifest["clips"].as_array().unwrap().len(), 4);
        assert_eq!(manifest["seed"]["frames"].as_array().unwrap().len(), 6);
        assert_eq!(manifest["sources"]["licence"], "CC BY-NC 4.0");
        let text = std::fs::read_to_string(out_dir.join("manifest.json")).unwrap();
        let typed =
            touchwalker_motion::contract::DatasetManifest::from_json(&text).expect("the typed manifest reads back");
        assert_eq!((typed.clips.len(), typed.carried.layout_hash.as_str()), (4, typed.carried.layout.hash().as_str()));
        outputs.push((
            std::fs::read(out_dir.join("dataset.safetensors")).unwrap(),
            std::fs::read(out_dir.join("manifest.json")).unwrap(),
        ));
    }
    assert!(outputs[0] == outputs[1], "two builds of the same input differ");
}

#[test]
fn a_broken_bvh_file_is_a_one_line_error_with_its_line_and_a_non_zero_exit() {
    let dir = tempdir("broken");
    let file = dir.join("truncated.bvh");
    std::fs::write(&file, "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Xposition Yposition Zposition\n}\nMOTION\nFrames: 3\nFrame Time: 0.0333\n1 2 3\n").unwrap();
    let out = server().args(["dataset", "layout", "--bvh"]).arg(&file).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1));
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains("truncated.bvh:10: truncated motion section"), "{stderr}");
    let out =
        server().args(["dataset", "build", "--bvh"]).arg(&file).arg("--out").arg(dir.join("out")).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no clip could be read"));
}

#[test]
fn layout_prints_names_offsets_and_sizes() {
    let out =
        server().args(["dataset", "layout", "--bvh"]).arg(data("dataset-1_walk_normal_001.bvh.gz")).output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    assert!(
        stdout.contains("21 joints") && stdout.contains("x_t: 1220 values") && stdout.contains("y_t: 194 values"),
        "{stdout}"
    );
}
