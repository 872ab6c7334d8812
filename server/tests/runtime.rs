//! The runtime against the shipped model and the real ONNX Runtime: walking, safety, batching,
//! loading errors.

mod common;

use std::path::{Path, PathBuf};

use common::{repo, tempdir};

use glam::Vec2;
use touchwalker_motion::AvatarFrame;
use touchwalker_motion::rotation::wrap_angle;
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::runtime::{Engine, EngineOptions, Model, ModelError, MotionState, StepError, StepInput};

fn shipped_model() -> PathBuf {
    repo().join("models/motionnet.onnx")
}

fn engine() -> Engine {
    let model = Model::load(&shipped_model(), None, 1).expect("the shipped model loads (run scripts/setup.sh first)");
    Engine::new(model, EngineOptions::default())
}

#[test]
fn a_synthetic_two_finger_walk_moves_the_avatar_forward_with_alternating_contacts() {
    let mut engine = engine();
    let mut state = engine.new_state(AvatarFrame::IDENTITY);
    let start = state.current().avatar;
    let walk = SyntheticWalk { fps: engine.model.fps, ..SyntheticWalk::default() };
    let mut contacts = Vec::new();
    for frame in 0..300 {
        let (results, _) = engine.step(&mut [&mut state], &[walk.input(frame)]);
        let pose = results.into_iter().next().unwrap().expect("every step succeeds");
        contacts.push(pose.contacts);
    }
    let end = state.current().avatar;
    let forward = (end.origin_m - start.origin_m).dot(start.facing());
    assert!(forward >= 1.5, "moved {forward:.2} m forward in 300 frames");
    // No turn asked: the held facing target keeps the avatar on its line.
    let (offset, turned) = start.relative(&end);
    assert!(turned.abs() < 0.1 && offset.x.abs() < 0.5, "walked straight ahead, not {offset} m / {turned} rad");
    // Contacts alternate: each foot lands and lifts repeatedly, and not always together.
    for side in 0..2 {
        let changes = contacts.windows(2).filter(|w| w[0][side] != w[1][side]).count();
        assert!(changes >= 10, "foot {side} changed contact state only {changes} times");
    }
    // Single-support phases alternate between the feet: left, right, left, ...
    let mut phases: Vec<usize> = Vec::new();
    for c in &contacts {
        if c[0] != c[1] {
            let foot = usize::from(c[1]);
            if phases.last() != Some(&foot) {
                phases.push(foot);
            }
        }
    }
    assert!(phases.len() >= 8, "only {} single-support phases: {phases:?}", phases.len());
}

#[test]
fn a_nan_input_never_reaches_the_history() {
    let mut engine = engine();
    let mut state = engine.new_state(AvatarFrame::IDENTITY);
    let before: Vec<_> = state.history().iter().cloned().collect();
    let bad = StepInput { feet: [Some(Vec2::new(f32::NAN, 0.0)), None], ..StepInput::default() };
    let (results, _) = engine.step(&mut [&mut state], &[bad]);
    assert!(matches!(&results[0], Err(StepError::BadInput(m)) if m.contains("left foot")), "{:?}", results[0]);
    assert_eq!(state.history().iter().cloned().collect::<Vec<_>>(), before);
    // Range limits are the server's (serve::adapter); the runtime refuses what would poison it.
    let endless =
        StepInput { feet: [None, Some(Vec2::new(0.0, 0.3))], turn_rad: Some(f32::INFINITY), ..StepInput::default() };
    let (results, _) = engine.step(&mut [&mut state], &[endless]);
    assert!(matches!(&results[0], Err(StepError::BadInput(m)) if m.contains("turn")), "{:?}", results[0]);
    // The session still works afterwards.
    let (results, _) = engine.step(&mut [&mut state], &[StepInput::default()]);
    assert!(results[0].is_ok());
}

#[test]
fn feet_given_in_an_earlier_frame_are_moved_into_the_current_one_through_the_ground() {
    // The model's own input (foot locking reads fingers relative to the body now, and holds a
    // planted foot anyway).
    let model = Model::load(&shipped_model(), None, 1).expect("the shipped model loads");
    let mut engine = Engine::new(model, EngineOptions::MODEL_ONLY);
    let walk = SyntheticWalk { fps: engine.model.fps, ..SyntheticWalk::default() };
    let mut state = engine.new_state(AvatarFrame::IDENTITY);
    for frame in 0..20 {
        let (results, _) = engine.step(&mut [&mut state], &[walk.input(frame)]);
        results[0].as_ref().expect("walks");
    }
    let feet = walk.input(20).feet;
    let (earlier, current) = (state.avatar_at(state.frame - 2).expect("kept"), state.current().avatar);
    assert_ne!(earlier, current, "the avatar moved in two steps");
    // The same ground positions, once in frame t-2 and once converted by hand into frame t.
    let in_current = feet.map(|f| f.map(|p| current.local_from_world_ground(earlier.world_from_local_ground(p))));
    let mut by_hand = state.clone();
    let given = StepInput { feet, frame_tick: Some(state.frame - 2), ..StepInput::default() };
    let converted = StepInput { feet: in_current, ..StepInput::default() };
    let (a, _) = engine.step(&mut [&mut state], &[given]);
    let (b, _) = engine.step(&mut [&mut by_hand], &[converted]);
    let (a, b) = (a[0].as_ref().expect("steps"), b[0].as_ref().expect("steps"));
    assert!((a.root_position_m - b.root_position_m).length() < 1e-4, "{} vs {}", a.root_position_m, b.root_position_m);
    // Older than the frames kept: the oldest; ahead of the session: refused, naming the field.
    assert!(state.avatar_at(0).is_ok());
    let ahead = StepInput { frame_tick: Some(state.frame + 1), ..StepInput::default() };
    let (results, _) = engine.step(&mut [&mut state], &[ahead]);
    assert!(matches!(&results[0], Err(StepError::BadInput(m)) if m.contains("frame_tick")), "{:?}", results[0]);
}

#[test]
fn only_an_input_marked_reused_carries_the_last_step_on() {
    // A client's own input in an earlier frame is the model's to step, whether or not its feet
    // equal the last input's; the stepper's repeat of a late input (`reused`) carries the step on.
    let mut engine = engine();
    let walk = SyntheticWalk { fps: engine.model.fps, ..SyntheticWalk::default() };
    let mut state = engine.new_state(AvatarFrame::IDENTITY);
    for frame in 0..20 {
        let (results, _) = engine.step(&mut [&mut state], &[walk.input(frame)]);
        results[0].as_ref().expect("walks");
    }
    let same = StepInput { frame_tick: Some(state.frame), ..walk.input(19) };
    let nudged = StepInput { feet: same.feet.map(|f| f.map(|p| p + Vec2::splat(1e-5))), ..same };
    let repeat = StepInput { reused: true, ..same };
    let root = |engine: &mut Engine, input: StepInput| {
        let mut state = state.clone();
        let (results, _) = engine.step(&mut [&mut state], &[input]);
        results[0].as_ref().expect("steps").root_position_m
    };
    let (same, nudged, repeat) = (root(&mut engine, same), root(&mut engine, nudged), root(&mut engine, repeat));
    assert!((same - nudged).length() < 1e-4, "equal feet are no repeat: {same} vs {nudged}");
    assert!((repeat - same).length() > 1e-4, "a repeat carries the step on: {repeat} vs {same}");
}

#[test]
fn one_bad_session_does_not_disturb_the_batch_and_batching_equals_stepping_alone() {
    let mut engine = engine();
    let walk = SyntheticWalk { fps: engine.model.fps, ..SyntheticWalk::default() };
    let starts: Vec<AvatarFrame> = (0..8)
        .map(|i| AvatarFrame { origin_m: Vec2::new(i as f32, -(i as f32)), heading_rad: 0.4 * i as f32 })
        .collect();
    let mut batched: Vec<MotionState> = starts.iter().map(|s| engine.new_state(*s)).collect();
    let mut worst = 0.0f32;
    for frame in 0..20u64 {
        let mut inputs: Vec<StepInput> = (0..8).map(|i| walk.input(frame + 3 * i)).collect();
        if frame == 10 {
            inputs[3].feet[0] = Some(Vec2::new(f32::NAN, 1.0));
        }
        // Each session stepped alone from the very state the batch starts from.
        let mut alone: Vec<MotionState> = batched.clone();
        let mut refs: Vec<&mut MotionState> = batched.iter_mut().collect();
        let (batch_results, _) = engine.step(&mut refs, &inputs);
        for (i, state) in alone.iter_mut().enumerate() {
            let (single, _) = engine.step(&mut [state], &[inputs[i]]);
            assert_eq!(single[0].is_ok(), batch_results[i].is_ok());
            for (p, q) in batched[i].current().joint_positions_m.iter().zip(&state.current().joint_positions_m) {
                worst = worst.max((*p - *q).abs().max_element());
            }
        }
        assert_eq!(batch_results.iter().filter(|r| r.is_err()).count(), usize::from(frame == 10));
    }
    assert!(worst < 1e-5, "batched and single steps differ by {worst} m");
}

#[test]
fn a_missing_library_or_model_is_a_clear_error() {
    let missing =
        Model::load(&shipped_model(), Some(Path::new("/nonexistent/libonnxruntime.so")), 1).err().expect("refused");
    assert!(matches!(missing, ModelError::LibraryMissing { .. }));
    assert!(missing.to_string().contains("/nonexistent/libonnxruntime.so"), "{missing}");
    let no_model = Model::load(Path::new("/nonexistent/model.onnx"), None, 1).err().expect("refused");
    assert!(no_model.to_string().contains("/nonexistent/model.onnx"));
}

#[test]
fn a_broken_library_is_a_clear_error_not_a_panic() {
    let dir = tempdir("broken-lib");
    let fake = dir.join("libonnxruntime.so");
    std::fs::write(&fake, b"not a shared library").unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_touchwalker-server"))
        .args(["bench", "--sessions", "1", "--frames", "1", "--ort-lib"])
        .arg(&fake)
        .arg("--model")
        .arg(shipped_model())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("cannot load ONNX Runtime from"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}

/// A copy of the shipped model in a directory of its own, and its sidecar as JSON to edit.
fn copied_model(name: &str) -> (PathBuf, serde_json::Value) {
    let onnx = tempdir(name).join("motionnet.onnx");
    std::fs::copy(shipped_model(), &onnx).expect("a copy of the shipped model");
    let text = std::fs::read_to_string(shipped_model().with_extension("json")).expect("the shipped sidecar");
    (onnx, serde_json::from_str(&text).expect("the sidecar is JSON"))
}

/// Writes `sidecar` beside the model `onnx`.
fn write_sidecar(onnx: &Path, sidecar: &serde_json::Value) {
    let text = serde_json::to_string(sidecar).expect("JSON");
    std::fs::write(onnx.with_extension("json"), text).expect("the edited sidecar written");
}

#[test]
fn a_model_trained_on_another_layout_is_refused_saying_which_side_differs() {
    let (onnx, mut sidecar) = copied_model("layout");
    // As if trained by a future feature code with a longer `f` segment.
    let layout = &mut sidecar["manifest"]["layout"];
    layout["input"][0]["size"] = serde_json::json!(72);
    let edited: touchwalker_motion::FeatureLayout = serde_json::from_value(layout.clone()).unwrap();
    sidecar["manifest"]["layout_hash"] = serde_json::json!(edited.hash());
    write_sidecar(&onnx, &sidecar);
    let err = Model::load(&onnx, None, 1).err().expect("refused");
    let text = err.to_string();
    assert!(matches!(err, ModelError::LayoutMismatch { .. }), "{text}");
    assert!(text.contains("trained on layout") && text.contains("`f`"), "{text}");
    // A sidecar whose hash does not fit its own layout is called corrupt.
    sidecar["manifest"]["layout_hash"] = serde_json::json!("0000000000000000");
    write_sidecar(&onnx, &sidecar);
    assert!(Model::load(&onnx, None, 1).err().unwrap().to_string().contains("edited or is corrupt"));
}

#[test]
fn a_sidecar_of_another_format_version_is_refused_saying_which() {
    let (onnx, mut sidecar) = copied_model("format");
    sidecar["format_version"] = serde_json::json!(7);
    write_sidecar(&onnx, &sidecar);
    let text = Model::load(&onnx, None, 1).err().expect("refused").to_string();
    assert!(text.contains("`touchwalker-model` version 7, this build reads version 1"), "{text}");
    // An unversioned sidecar (as written before formats had versions) is named as such.
    sidecar.as_object_mut().unwrap().remove("format");
    write_sidecar(&onnx, &sidecar);
    let text = Model::load(&onnx, None, 1).err().expect("refused").to_string();
    assert!(text.contains("format is missing, expected `touchwalker-model`"), "{text}");
}

/// x rows around the model's seed pose: the same walk for many sessions at different phases.
fn walking_rows(engine: &mut Engine, sessions: u64) -> Vec<MotionState> {
    let walk = SyntheticWalk { fps: engine.model.fps, ..SyntheticWalk::default() };
    let mut states: Vec<MotionState> = (0..sessions).map(|_| engine.new_state(AvatarFrame::IDENTITY)).collect();
    for frame in 0..5u64 {
        let inputs: Vec<StepInput> = (0..sessions).map(|i| walk.input(frame + i)).collect();
        let mut refs: Vec<&mut MotionState> = states.iter_mut().collect();
        engine.step(&mut refs, &inputs);
    }
    states
}

#[test]
fn a_large_batch_split_across_inference_threads_equals_one_thread() {
    let mut one = engine();
    let mut two = Engine::new(Model::load(&shipped_model(), None, 2).expect("loads"), EngineOptions::default());
    assert_eq!(two.model.threads(), 2);
    // Split whatever one thread would take.
    two.model.split_above = std::time::Duration::ZERO;
    // 130 rows: over the split threshold, and not an even split.
    let mut a = walking_rows(&mut one, 130);
    let mut b = a.clone();
    let walk = SyntheticWalk { fps: one.model.fps, ..SyntheticWalk::default() };
    let inputs: Vec<StepInput> = (0..130u64).map(|i| walk.input(7 + i)).collect();
    let (ra, _) = one.step(&mut a.iter_mut().collect::<Vec<_>>(), &inputs);
    let (rb, _) = two.step(&mut b.iter_mut().collect::<Vec<_>>(), &inputs);
    assert!(ra.iter().chain(&rb).all(Result::is_ok));
    for (p, q) in a.iter().zip(&b) {
        assert_eq!(p.current().joint_positions_m, q.current().joint_positions_m, "rows moved between threads");
    }
}

#[test]
fn the_shipped_int8_model_loads_as_int8_and_walks_like_the_float_one() {
    let model = Model::load(&repo().join("models/motionnet-int8.onnx"), None, 1).expect("the int8 model loads");
    assert_eq!(model.precision, "int8");
    assert_eq!(engine().model.precision, "fp32");
    let mut int8 = Engine::new(model, EngineOptions::default());
    let mut float = engine();
    let walk = SyntheticWalk { fps: float.model.fps, ..SyntheticWalk::default() };
    let (mut qs, mut fs) = (int8.new_state(AvatarFrame::IDENTITY), float.new_state(AvatarFrame::IDENTITY));
    for frame in 0..90u64 {
        int8.step(&mut [&mut qs], &[walk.input(frame)]).0.remove(0).expect("int8 steps");
        float.step(&mut [&mut fs], &[walk.input(frame)]).0.remove(0).expect("float steps");
    }
    let (q, f) = (qs.current().avatar.origin_m, fs.current().avatar.origin_m);
    assert!(f.length() > 1.0, "the float avatar walked ({f})");
    assert!(
        (q - f).length() < 0.1 * f.length(),
        "after 3 s of walking the int8 avatar is at {q}, the float one at {f}"
    );
}

/// Releasing the facing joystick ends the turn: the heading after the release stays within a
/// small overshoot of where it was when the stick came back (walking, at the web client's full
/// rate, a gentle turn and the model's limit). Before the held target was dropped on release the
/// avatar went on turning 0.012-0.053 rad here; now under 0.01.
#[test]
fn releasing_the_joystick_stops_the_turn_where_the_heading_is() {
    let mut engine = engine();
    for turn_rad in [0.0524_f32, 0.0153, 0.0888] {
        let mut state = engine.new_state(AvatarFrame::IDENTITY);
        let turning = SyntheticWalk { fps: engine.model.fps, turn_rad, ..SyntheticWalk::default() };
        for frame in 0..90 {
            engine.step(&mut [&mut state], &[turning.input(frame)]).0.remove(0).expect("a step");
        }
        let released_at = state.current().avatar.heading_rad;
        let mut after = Vec::new();
        for frame in 90..180 {
            let input = StepInput { turn_rad: None, ..turning.input(frame) };
            engine.step(&mut [&mut state], &[input]).0.remove(0).expect("a step");
            after.push(wrap_angle(state.current().avatar.heading_rad - released_at));
        }
        let most = after.iter().fold(0.0_f32, |m, a| m.max(a.abs()));
        let end = *after.last().unwrap();
        eprintln!("turn {turn_rad} rad/step: after the release at most {most:.3} rad, at 3 s {end:.3} rad");
        assert!(most < 0.02, "turn {turn_rad}: kept turning {most:.3} rad after the release ({after:?})");
        assert!(end.abs() < 0.02, "turn {turn_rad}: settled {end:.3} rad from the release heading");
    }
}

/// `walk`'s finger pattern turned by `angle_rad` (positive: toward the avatar's left), so the body
/// is asked to travel that way while facing forward.
fn turned(walk: &SyntheticWalk, frame: u64, angle_rad: f32) -> StepInput {
    let input = walk.input(frame);
    let turn = Vec2::from_angle(-angle_rad);
    StepInput { feet: input.feet.map(|f| f.map(|p| turn.rotate(p))), ..input }
}

/// Net ground speed of the avatar over `states` (m/s, from the first to the last).
fn net_speed(start: AvatarFrame, end: AvatarFrame, steps: usize, fps: f32) -> f32 {
    start.origin_m.distance(end.origin_m) / (steps as f32 / fps)
}

#[test]
fn with_foot_locking_side_steps_go_sideways_at_the_asked_speed_and_without_they_do_not() {
    let walk = SyntheticWalk { speed_m_per_s: 1.0, ..SyntheticWalk::default() };
    let left = std::f32::consts::FRAC_PI_2;
    let mut results = Vec::new();
    for options in [EngineOptions::default(), EngineOptions::MODEL_ONLY] {
        let model = Model::load(&shipped_model(), None, 1).expect("the shipped model loads");
        let mut engine = Engine::new(model, options);
        let mut state = engine.new_state(AvatarFrame::IDENTITY);
        for frame in 0..60 {
            engine.step(&mut [&mut state], &[turned(&walk, frame, left)]).0[0].as_ref().expect("steps");
        }
        let start = state.current().avatar;
        for frame in 60..210 {
            engine.step(&mut [&mut state], &[turned(&walk, frame, left)]).0[0].as_ref().expect("steps");
        }
        let (moved, _) = start.relative(&state.current().avatar);
        let velocity = moved / (150.0 / engine.model.fps);
        results.push((velocity.y.atan2(velocity.x).to_degrees().abs(), velocity.length()));
    }
    let (locked, model_only) = (results[0], results[1]);
    // Asked: 1 m/s toward +x (left), i.e. 0° from the x axis.
    assert!(locked.0 < 10.0 && (0.8..1.2).contains(&locked.1), "locked: {locked:?} (deg off, m/s)");
    assert!(model_only.0 > 20.0, "the model alone walks mostly forward: {model_only:?}");
}

#[test]
fn two_still_fingers_hold_the_avatar_still() {
    let fingers = StepInput { feet: [Some(Vec2::new(0.1, 0.0)), Some(Vec2::new(-0.1, 0.0))], ..StepInput::default() };
    let mut creep = Vec::new();
    for options in [EngineOptions::default(), EngineOptions::MODEL_ONLY] {
        let model = Model::load(&shipped_model(), None, 1).expect("the shipped model loads");
        let mut engine = Engine::new(model, options);
        let mut state = engine.new_state(AvatarFrame::IDENTITY);
        for _ in 0..30 {
            engine.step(&mut [&mut state], &[fingers]).0[0].as_ref().expect("steps");
        }
        let start = state.current().avatar;
        for _ in 0..120 {
            engine.step(&mut [&mut state], &[fingers]).0[0].as_ref().expect("steps");
        }
        creep.push(net_speed(start, state.current().avatar, 120, engine.model.fps));
    }
    assert!(creep[0] < 0.005, "held still: {:.4} m/s", creep[0]);
    assert!(creep[1] > creep[0], "the model alone creeps more: {creep:?}");
}

#[test]
fn a_lifted_hand_brings_a_running_avatar_to_a_stand_instead_of_running_on() {
    let run = SyntheticWalk { speed_m_per_s: 3.0, stance_frames: 7, swing_frames: 13, ..SyntheticWalk::default() };
    let mut after_lift = Vec::new();
    for stand in [EngineOptions::default().stand_after_steps, None] {
        let model = Model::load(&shipped_model(), None, 1).expect("the shipped model loads");
        let mut engine = Engine::new(model, EngineOptions { stand_after_steps: stand, ..EngineOptions::default() });
        let mut state = engine.new_state(AvatarFrame::IDENTITY);
        for frame in 0..90 {
            engine.step(&mut [&mut state], &[run.input(frame)]).0[0].as_ref().expect("steps");
        }
        let mut poses = Vec::new();
        for _ in 0..90 {
            poses.push(engine.step(&mut [&mut state], &[StepInput::default()]).0.remove(0).expect("steps"));
        }
        // The last second of the three lifted.
        after_lift.push(net_speed(poses[59].avatar, poses[89].avatar, 30, engine.model.fps));
        if stand.is_some() {
            assert!(poses[89].contacts.iter().all(|&c| c), "stands on both feet: {:?}", poses[89].contacts);
        }
    }
    assert!(after_lift[0] < 0.02, "came to a stand: {:.3} m/s", after_lift[0]);
    assert!(after_lift[1] > 0.5, "without the rule it runs on: {:.3} m/s", after_lift[1]);
}

#[test]
fn a_finger_that_lands_again_nearby_between_two_ticks_does_not_throw_the_body() {
    let mut engine = engine();
    let mut state = engine.new_state(AvatarFrame::IDENTITY);
    let still = StepInput { feet: [Some(Vec2::new(0.1, 0.0)), Some(Vec2::new(-0.1, 0.0))], ..StepInput::default() };
    for _ in 0..30 {
        engine.step(&mut [&mut state], &[still]).0[0].as_ref().expect("steps");
    }
    // The left finger lifts and lands 0.35 m ahead within one tick (the wire has no touch ids).
    let relanded = StepInput { feet: [Some(Vec2::new(0.1, 0.35)), Some(Vec2::new(-0.1, 0.0))], ..still };
    let before = state.current().avatar.origin_m;
    engine.step(&mut [&mut state], &[relanded]).0[0].as_ref().expect("steps");
    let jump = before.distance(state.current().avatar.origin_m);
    assert!(jump < 0.05, "the body moved {jump:.3} m in one tick");
}
