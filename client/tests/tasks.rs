//! The study tasks end to end through a real server (the release binary, the shipped model and
//! clips, the shipped scenes served at /scenes/): `touchwalker-client bot --task` plays them with
//! the planner, the same stage rules the browser runs, marks and moves. The TouchWalker bot
//! completes the tutorial and every stage of Task 1 and crosses Task 2; the joystick bot completes
//! Task 1; and over several seeds the Task 2 water contacts of both are measured and compared.

mod common;

use std::process::Command;

use common::Server;

/// Runs `bot --task` and returns its JSON report.
fn task_bot(server: &Server, task: &str, condition: &str, seed: u64) -> serde_json::Value {
    let json =
        std::env::temp_dir().join(format!("touchwalker-task-{task}-{condition}-{seed}-{}.json", std::process::id()));
    let output = Command::new(env!("CARGO_BIN_EXE_touchwalker-client"))
        .args(["bot", "--url", &server.ws_url(), "--task", task, "--condition", condition])
        .args(["--seed", &seed.to_string(), "--max-stage-secs", "120", "--json"])
        .arg(&json)
        .output()
        .expect("the bot runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&output.stderr));
    let report = std::fs::read_to_string(&json).unwrap_or_else(|_| panic!("the bot wrote no report: {stdout}"));
    let _ = std::fs::remove_file(&json);
    serde_json::from_str(&report).expect("the report is JSON")
}

fn stages(report: &serde_json::Value) -> &Vec<serde_json::Value> {
    report["stages"].as_array().expect("stages")
}

fn completes(report: &serde_json::Value, names: &[&str]) {
    let played: Vec<&str> = stages(report).iter().filter_map(|s| s["stage"].as_str()).collect();
    assert_eq!(played, names, "{report}");
    for stage in stages(report) {
        assert_eq!(stage["completed"], true, "{} not completed: {stage}", stage["stage"]);
        assert!(stage["completion_time_s"].as_f64().is_some_and(|t| t > 2.0), "{stage}");
    }
    assert_eq!(report["completed"], true);
    assert_eq!(report["errors"].as_array().map(Vec::len), Some(0), "the server refused nothing: {report}");
}

fn stage<'a>(report: &'a serde_json::Value, name: &str) -> &'a serde_json::Value {
    stages(report).iter().find(|s| s["stage"] == name).unwrap_or_else(|| panic!("no stage {name}"))
}

#[test]
fn the_touchwalker_bot_completes_the_tutorial_and_every_stage_of_task_1() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&["--no-record"]);
    let tutorial = task_bot(&server, "tutorial", "touchwalker", 1);
    completes(&tutorial, &["tutorial-1", "tutorial-2", "tutorial-3"]);
    assert_eq!(tutorial["stages"][0]["goals_reached"], 4, "four goals in the direction stage");
    let t1 = task_bot(&server, "t1", "touchwalker", 1);
    completes(&t1, &["s1", "s2", "s3", "s4", "s5"]);
    assert_eq!(stage(&t1, "s4")["button_presses"], 5, "all five buttons");
}

#[test]
fn the_joystick_bot_completes_every_stage_of_task_1() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&["--no-record"]);
    let t1 = task_bot(&server, "t1", "joystick", 1);
    assert_eq!(t1["condition"], "joystick");
    completes(&t1, &["s1", "s2", "s3", "s4", "s5"]);
    assert_eq!(stage(&t1, "s4")["button_presses"], 5);
}

/// The paper's headline objective result, by machine: stepping-stone water contacts per
/// condition over five seeds. Both bots must cross; the figures are printed for the docs.
#[test]
fn task_2_is_crossed_in_both_conditions_and_touchwalker_touches_the_water_less() {
    let _turn = common::one_at_a_time();
    let server = Server::start(&["--no-record"]);
    let mut water = [Vec::new(), Vec::new()];
    for seed in 1..=5 {
        for (i, condition) in ["touchwalker", "joystick"].into_iter().enumerate() {
            let report = task_bot(&server, "t2", condition, seed);
            completes(&report, &["t2"]);
            water[i].push(stage(&report, "t2")["water_contacts"].as_u64().expect("a count"));
        }
    }
    eprintln!("Task 2 water contacts, seeds 1-5: touchwalker {:?}, joystick {:?}", water[0], water[1]);
    let total = |v: &Vec<u64>| v.iter().sum::<u64>();
    assert!(
        total(&water[0]) < total(&water[1]),
        "touchwalker {:?} vs joystick {:?}: the footholds planned for the fingers keep it drier",
        water[0],
        water[1]
    );
}
