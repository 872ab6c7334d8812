//! A study's participants, steps and answers through the recording's store, on SQLite and (where
//! `TOUCHWALKER_TEST_POSTGRES` names a server: `scripts/with-postgres.sh`) PostgreSQL: orders
//! counterbalanced by creation, answers checked and replaced when given again, steps started and
//! ended, and everything back after a restart: the participants' links too (kept only as SHA-256
//! hashes: the raw token is nowhere in the recording) and the stage each reached; a voided link
//! (a new one given, the study ended) stays void and is told apart from a token never issued.
//! The HTTP side, the dashboard and a whole machine-run study: client/web/tests/study.test.js and
//! client/web/tests/resume.test.js.

#![allow(clippy::unwrap_used)]

mod common;

use std::path::PathBuf;

use touchwalker_proto::Secret;
use touchwalker_server::record::Target;
use touchwalker_server::serve::{ParticipantBook, TokenCheck};
use touchwalker_server::study::{Status, Study, token_sha256};

fn study_file() -> PathBuf {
    common::repo().join("studies/example.toml")
}

fn token_of(study: &Study, label: &str) -> Secret {
    let join = study.participants().into_iter().find(|p| p.participant == label).unwrap().join.unwrap();
    Secret::new(join.split("token=").nth(1).unwrap())
}

fn check(study: &Study, token: &Secret) -> TokenCheck {
    ParticipantBook::check(study, token)
}

fn valid(label: &str) -> TokenCheck {
    TokenCheck::Valid(label.to_owned())
}

/// Everything the recording holds, as bytes a person could grep: the SQLite file and its WAL, or
/// every study table of the PostgreSQL database as text.
fn recording_text(study: &Study, target: &Target) -> String {
    match target {
        Target::Sqlite(path) => {
            let mut bytes = std::fs::read(path).unwrap();
            bytes.extend(std::fs::read(format!("{}-wal", path.display())).unwrap_or_default());
            String::from_utf8_lossy(&bytes).into_owned()
        }
        Target::Postgres(_) => study
            .with_store(|store| {
                let tokens = store.tokens(&study.file.id)?;
                Ok(format!("{tokens:?}"))
            })
            .unwrap(),
    }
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
    let p02_token = token_of(&study, "P02");
    assert_eq!(check(&study, &old_token), valid("P01"));
    assert_eq!(check(&study, &Secret::new("0".repeat(48))), TokenCheck::Unknown, "a guess");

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
    // P01 is in Task 1 (step 3, five stages) and reaches its third stage.
    assert_eq!(study.reach_stage("P01", 3, 2).unwrap().stage, Some(2));
    assert_eq!(study.reach_stage("P01", 3, 5).unwrap_err().status, 400, "t1 has stages 0..4");
    assert_eq!(study.reach_stage("P01", 4, 0).unwrap_err().status, 409, "not the current step");
    assert_eq!(study.reach_stage("P02", 0, 0).unwrap_err().status, 409, "not started");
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
    assert_eq!(p01.stage, Some(2), "the stage P01 reached survives the restart");
    // The links survive the restart: the same token opens again, though it cannot be shown.
    assert_eq!(check(&again, &old_token), valid("P01"), "the link from before the restart works");
    assert_eq!(check(&again, &p02_token), valid("P02"));
    assert!(p01.join.is_none() && p01.link_issued_ms.is_some(), "only the hash was kept: {:?}", p01.join);
    // At rest, only hashes.
    let at_rest = recording_text(&again, target);
    for token in [&old_token, &p02_token] {
        assert!(!at_rest.contains(token.expose()), "a raw token is in the recording");
        assert!(at_rest.contains(&token_sha256(token)), "the token's hash is in the recording");
    }
    // A new link: the old one is void (not unknown), the new one works.
    again.control("P01", "link").unwrap();
    let new_token = token_of(&again, "P01");
    assert_eq!(check(&again, &old_token), TokenCheck::Void("the experimenter gave a new link".into()));
    assert_eq!(check(&again, &new_token), valid("P01"));
    assert_eq!(check(&again, &Secret::new("f".repeat(48))), TokenCheck::Unknown, "a guess is not void");
    drop(again);
    let again = Study::open(&study_file(), &scenes, target).unwrap();
    assert_eq!(
        check(&again, &old_token),
        TokenCheck::Void("the experimenter gave a new link".into()),
        "void stays void"
    );
    assert_eq!(check(&again, &new_token), valid("P01"), "the new link survives a restart too");
    assert!(!recording_text(&again, target).contains(new_token.expose()));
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
    again.end().unwrap();
    let ended = TokenCheck::Void("the study has ended".into());
    assert_eq!(check(&again, &new_token), ended, "an ended study voids every link");
    assert_eq!(check(&again, &p02_token), ended);
    assert_eq!(again.create(None).unwrap_err().status, 409);
    assert_eq!(again.control("P01", "link").unwrap_err().status, 409);
    drop(again);
    // Started again, the study runs again with a new link for everyone; the ended ones stay void.
    let again = Study::open(&study_file(), &scenes, target).unwrap();
    assert_eq!(check(&again, &new_token), ended);
    assert_eq!(check(&again, &p02_token), ended);
    let fresh = token_of(&again, "P02");
    assert_eq!(check(&again, &fresh), valid("P02"));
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
