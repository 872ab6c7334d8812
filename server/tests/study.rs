//! A study's participants, steps and answers through the recording's store, on SQLite and (where
//! `TOUCHWALKER_TEST_POSTGRES` names a server: `scripts/with-postgres.sh`) PostgreSQL: orders
//! counterbalanced by creation, answers checked and replaced when given again, steps started and
//! ended, and everything back after a restart, with fresh tokens (the old links no longer work).
//! The HTTP side, the dashboard and a whole machine-run study: client/web/tests/study.test.js.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::PathBuf;

use touchwalker_proto::Secret;
use touchwalker_server::record::Target;
use touchwalker_server::serve::ParticipantBook;
use touchwalker_server::study::{Status, Study};

fn study_file() -> PathBuf {
    common::repo().join("studies/example.toml")
}

fn token_of(study: &Study, label: &str) -> Secret {
    let join = study.participants().into_iter().find(|p| p.participant == label).unwrap().join.unwrap();
    Secret::new(join.split("token=").nth(1).unwrap())
}

fn answers(pairs: &[(&str, serde_json::Value)]) -> serde_json::Map<String, serde_json::Value> {
    pairs.iter().map(|(k, v)| ((*k).to_owned(), v.clone())).collect()
}

fn run_and_restart(target: &Target) {
    let scenes = common::repo().join("scenes");
    let study = Study::open(&study_file(), &scenes, target).unwrap();
    let p01 = study.create(None).unwrap();
    let p02 = study.create(Some("P02".into())).unwrap();
    assert_eq!(p01.order, ["touchwalker", "joystick"]);
    assert_eq!(p02.order, ["joystick", "touchwalker"]);
    assert!(study.create(Some("P02".into())).unwrap_err().message.contains("exists"));
    assert!(study.create(Some("P 3".into())).unwrap_err().message.contains("letters"));
    let old_token = token_of(&study, "P01");
    assert_eq!(ParticipantBook::participant(&study, &old_token).as_deref(), Some("P01"));

    // Not before the experimenter starts them; then consent, the demographic form.
    assert_eq!(study.finish_step("P01", 0).unwrap_err().status, 409);
    study.control("P01", "start").unwrap();
    study.finish_step("P01", 0).unwrap();
    let refused = study.finish_step("P01", 1).unwrap_err();
    assert!(refused.message.contains("lacks answers to age"), "{}", refused.message);
    let bad = study.answer("P01", "demographics", &answers(&[("age", serde_json::json!(7))])).unwrap_err();
    assert!(bad.message.contains("age") && bad.message.contains("outside"), "{}", bad.message);
    let wrong_form = study.answer("P01", "post_task", &answers(&[("emb1", serde_json::json!(3))])).unwrap_err();
    assert_eq!(wrong_form.status, 409, "{}", wrong_form.message);
    let demo = [
        ("age", serde_json::json!(30)),
        ("gender", serde_json::json!("woman")),
        ("dominant_hand", serde_json::json!("left")),
        ("vj_familiarity", serde_json::json!(2)),
        ("hand_length_cm", serde_json::json!(17.5)),
    ];
    assert_eq!(study.answer("P01", "demographics", &answers(&demo)).unwrap(), 5);
    // Given again: the later answer replaces the earlier.
    study.answer("P01", "demographics", &answers(&[("age", serde_json::json!(31))])).unwrap();
    study.finish_step("P01", 1).unwrap();
    study.choose_region("P01", 1.25).unwrap();
    assert!(study.choose_region("P01", 2.0).unwrap_err().message.contains("region_sizes"));
    study.set_notes("P01", "wore glasses".into()).unwrap();
    study.control("P01", "pause").unwrap();
    assert_eq!(study.finish_step("P01", 2).unwrap_err().status, 409, "paused");
    study.control("P01", "resume").unwrap();
    study.finish_step("P01", 2).unwrap();
    drop(study);

    let again = Study::open(&study_file(), &scenes, target).unwrap();
    let restored = again.participants();
    assert_eq!(restored.iter().map(|p| p.participant.as_str()).collect::<Vec<_>>(), ["P01", "P02"]);
    let p01 = &restored[0];
    assert_eq!((p01.current, p01.status), (3, Status::Running));
    assert_eq!(p01.region_scale, Some(1.25));
    assert_eq!(p01.notes.as_deref(), Some("wore glasses"));
    assert!(p01.steps[..3].iter().all(|s| s.started_ms.is_some() && s.ended_ms.is_some()));
    assert!(p01.steps[4..].iter().all(|s| s.started_ms.is_none()), "later steps wait");
    assert_eq!(restored[1].status, Status::Waiting);
    assert_eq!(ParticipantBook::participant(&again, &old_token), None, "the old link no longer works");
    assert_eq!(ParticipantBook::participant(&again, &token_of(&again, "P01")).as_deref(), Some("P01"));
    let rows = again.with_store(|store| store.answers("P01")).unwrap();
    assert_eq!(rows.len(), 5, "one row per item: the repeated answer replaced the first");
    let age = rows.iter().find(|r| r.item == "age").unwrap();
    assert_eq!((age.value.as_str(), age.condition.as_deref(), age.section.as_deref()), ("31", None, None));
    let steps = again.with_store(|store| store.steps("P02")).unwrap();
    assert_eq!(steps.len(), 12, "every step is recorded from the start");
    assert_eq!((steps[2].kind.as_str(), steps[2].condition.as_deref()), ("tutorial", Some("joystick")));
    let csv = again.answers_csv().unwrap();
    assert!(
        csv.starts_with("participant,form,condition,item,section,value,answered_ms\n")
            && csv.contains("P01,demographics,,age,,31,"),
        "{csv}"
    );
    again.end();
    assert_eq!(ParticipantBook::participant(&again, &token_of(&again, "P01")), None, "an ended study voids every link");
    assert_eq!(again.create(None).unwrap_err().status, 409);
}

#[test]
fn participants_steps_and_answers_survive_a_restart_sqlite() {
    let dir = common::tempdir("study-sqlite");
    run_and_restart(&Target::Sqlite(dir.join("study.db")));
}

#[test]
fn participants_steps_and_answers_survive_a_restart_postgres() {
    let Ok(base) = std::env::var("TOUCHWALKER_TEST_POSTGRES") else {
        eprintln!("TOUCHWALKER_TEST_POSTGRES is not set: the PostgreSQL twin did not run (scripts/with-postgres.sh)");
        return;
    };
    let db = format!("tw_study_{}", std::process::id());
    let mut admin = postgres::Client::connect(&base, postgres::NoTls).unwrap();
    admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db}")).unwrap();
    admin.batch_execute(&format!("CREATE DATABASE {db}")).unwrap();
    let (prefix, _) = base.rsplit_once('/').unwrap();
    run_and_restart(&Target::Postgres(format!("{prefix}/{db}")));
}
