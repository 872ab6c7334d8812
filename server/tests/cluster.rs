//! Sessions that move between servers through the PostgreSQL cluster store, in process, with the
//! shipped model: a drained server's lockstep session resumes on another and goes on with exactly
//! the poses it would have had without the move; a server running another model (the int8 one)
//! refuses it, naming both, and leaves it for one that can; a realtime session resumed on
//! another server while its first still holds the connection is stepped by one server at a time
//! (the first stops before the second steps it), no tick of it is recorded twice, and a session
//! beside it loses no frame. Runs where `TOUCHWALKER_TEST_POSTGRES`
//! names a server (`scripts/with-postgres.sh`); the cross-process test with a proxy and SIGKILL is
//! `tests/scale`.

#![allow(clippy::unwrap_used)]

mod walker;
mod ws;

use std::sync::Arc;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::oneshot;
use touchwalker_proto::{Bye, ClientMessage, Encoding, EventCode, Mode, ServerMessage, close};
use touchwalker_server::cluster::{ClusterStore, Identity};
use touchwalker_server::record::{Recorder, RecorderSummary, Target};
use touchwalker_server::runtime::synthetic::SyntheticWalk;
use touchwalker_server::serve::{self, Config, Extensions, Hooks, SessionStore};
use ws::{Client, HANG_GUARD, config, hello, repo, walk_input};

/// A fresh database on the test PostgreSQL server, if there is one.
fn postgres_target(name: &str) -> Option<String> {
    let Ok(base) = std::env::var("TOUCHWALKER_TEST_POSTGRES") else {
        eprintln!("TOUCHWALKER_TEST_POSTGRES is not set: `{name}` did not run (scripts/with-postgres.sh)");
        return None;
    };
    let db = format!("tw_{name}_{}", std::process::id());
    let mut admin = postgres::Client::connect(&base, postgres::NoTls).unwrap();
    admin.batch_execute(&format!("DROP DATABASE IF EXISTS {db}")).unwrap();
    admin.batch_execute(&format!("CREATE DATABASE {db}")).unwrap();
    let (prefix, _) = base.rsplit_once('/').unwrap();
    Some(format!("{prefix}/{db}"))
}

struct Server {
    address: std::net::SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    handle: tokio::task::JoinHandle<anyhow::Result<()>>,
    store: Option<Arc<ClusterStore>>,
    recorder: Option<Recorder>,
}

impl Server {
    /// A server with `model`, sharing the cluster store at `url` (none: a reference server).
    async fn start(name: &str, model: &str, url: Option<&str>) -> Self {
        Self::start_recording(name, model, url, false).await
    }

    /// The same, recording into the cluster's database too when `record` (as a deployment does).
    async fn start_recording(name: &str, model: &str, url: Option<&str>, record: bool) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let address = listener.local_addr().unwrap();
        let store = match url {
            Some(url) => {
                let identity = Identity { instance_id: name.into(), address: address.to_string(), host: "test".into() };
                let url = url.to_owned();
                let started = tokio::task::spawn_blocking(move || ClusterStore::start(&url, identity, 60_000));
                Some(Arc::new(started.await.unwrap().unwrap()))
            }
            None => None,
        };
        let config = Config { model: repo().join(model), record: "off".into(), ..config() };
        let recorder = match (record, url) {
            (true, Some(url)) => {
                let (target, run) = (Target::parse(url), touchwalker_server::record::run_row(&config));
                let started = tokio::task::spawn_blocking(move || {
                    Recorder::start(target.open().unwrap(), run, std::time::Duration::from_millis(50), 65_536)
                });
                Some(started.await.unwrap().unwrap())
            }
            _ => None,
        };
        let hooks = Hooks { tap: recorder.as_ref().map(Recorder::tap) };
        let (stop, stopped) = oneshot::channel::<()>();
        let extensions =
            Extensions { sessions: store.clone().map(|s| s as Arc<dyn SessionStore>), ..Extensions::default() };
        let handle = tokio::spawn(serve::run_extended(listener, config, hooks, extensions, async {
            let _ = stopped.await;
        }));
        Self { address, stop: Some(stop), handle, store, recorder }
    }

    async fn connect(&self) -> Client {
        Client::connect(self.address, Some(Encoding::MessagePack), None).await.unwrap()
    }

    async fn post(&self, path: &str) -> String {
        let mut stream = TcpStream::connect(self.address).await.unwrap();
        let request =
            format!("POST {path} HTTP/1.1\r\nHost: {}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n", self.address);
        stream.write_all(request.as_bytes()).await.unwrap();
        let mut response = String::new();
        tokio::time::timeout(HANG_GUARD, stream.read_to_string(&mut response)).await.unwrap().unwrap();
        response
    }

    /// Stops the server, its cluster store and its recorder (what it wrote, if it recorded).
    async fn stop(mut self) -> Option<RecorderSummary> {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        tokio::time::timeout(HANG_GUARD, &mut self.handle).await.unwrap().unwrap().unwrap();
        if let Some(store) = self.store {
            tokio::task::spawn_blocking(move || store.finish()).await.unwrap();
        }
        let recorder = self.recorder.take()?;
        Some(tokio::task::spawn_blocking(move || recorder.finish()).await.unwrap())
    }
}

/// `steps` lockstep steps of the synthetic walk from `from` (exclusive), their poses' root positions.
async fn walk(client: &mut Client, from: u64, to: u64) -> Vec<[f32; 3]> {
    let walk = SyntheticWalk::default();
    let mut roots = Vec::new();
    for tick in from + 1..=to {
        client.send(&walk_input(&walk, tick, tick)).await;
        let pose = client.recv_pose().await;
        assert_eq!(pose.tick, tick);
        roots.push(pose.root_position_m);
    }
    roots
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_drained_servers_session_goes_on_elsewhere_exactly_and_another_model_refuses_it() {
    let Some(url) = tokio::task::spawn_blocking(|| postgres_target("cluster_move")).await.unwrap() else { return };
    let reference = Server::start("reference", "models/motionnet.onnx", None).await;
    let a = Server::start("a", "models/motionnet.onnx", Some(&url)).await;
    let b = Server::start("b", "models/motionnet.onnx", Some(&url)).await;
    let int8 = Server::start("int8", "models/motionnet-int8.onnx", Some(&url)).await;

    // What the walk is without any move.
    let mut unmoved = reference.connect().await;
    unmoved.hello(Mode::Lockstep).await;
    let want = walk(&mut unmoved, 0, 40).await;

    let mut walker = a.connect().await;
    let first = walker.hello(Mode::Lockstep).await;
    let before = walk(&mut walker, 0, 20).await;
    assert_eq!(before, want[..20], "the same walk on any server");
    let mut other = a.connect().await;
    let second = other.hello(Mode::Lockstep).await;

    let answer = a.post("/admin/drain").await;
    assert!(answer.starts_with("HTTP/1.1 202") && answer.contains("\"sessions\":2"), "{answer}");
    for client in [&mut walker, &mut other] {
        let closed = client.until_close().await;
        assert_eq!(closed.code, Some(close::MOVED), "{closed:?}");
    }
    // The drained server returns by itself; its registration says it stopped.
    let Server { handle, store, .. } = a;
    tokio::time::timeout(HANG_GUARD, handle).await.unwrap().unwrap().unwrap();
    tokio::task::spawn_blocking(move || store.unwrap().finish()).await.unwrap();

    // The walker resumes on b and walks on as if nothing had happened.
    let mut walker = b.connect().await;
    let resumed = walker
        .hello_with(touchwalker_proto::ClientHello {
            resume_token: Some(first.resume_token.clone()),
            ..hello(Mode::Lockstep)
        })
        .await
        .unwrap();
    assert!(resumed.resumed && resumed.session_id == first.session_id, "{resumed:?}");
    assert_eq!((resumed.pose.tick, resumed.last_input_seq), (20, Some(20)));
    assert_eq!(resumed.pose.root_position_m, before[19], "the pose where it stopped");
    let after = walk(&mut walker, 20, 40).await;
    for (tick, (got, want)) in after.iter().zip(&want[20..]).enumerate() {
        let off = (0..3).map(|i| (got[i] - want[i]).abs()).fold(0.0f32, f32::max);
        assert!(off < 1e-4, "step {}: {got:?} moved, {want:?} unmoved", tick + 21);
    }

    // The int8 model cannot continue fp32 motion: refused with both models named, left saved.
    let mut refused = int8.connect().await;
    let token = Some(second.resume_token.clone());
    let closed = refused
        .hello_with(touchwalker_proto::ClientHello { resume_token: token.clone(), ..hello(Mode::Lockstep) })
        .await
        .unwrap_err();
    let Some(ServerMessage::Event(event)) = closed.messages.first() else { panic!("{closed:?}") };
    assert_eq!((event.code, closed.code), (EventCode::UnknownResumeToken, Some(close::UNKNOWN_RESUME_TOKEN)));
    assert!(
        event.message.contains(&second.model.hash) && event.message.contains("motionnet-int8"),
        "{}",
        event.message
    );
    let mut other = b.connect().await;
    let again = other
        .hello_with(touchwalker_proto::ClientHello { resume_token: token, ..hello(Mode::Lockstep) })
        .await
        .unwrap();
    assert!(again.resumed && again.session_id == second.session_id);

    // The cluster view lists both sessions on b; ended sessions are forgotten.
    let store = b.store.clone().unwrap();
    let view = tokio::task::spawn_blocking(move || store.overview()).await.unwrap().unwrap();
    let on: Vec<&str> = view["sessions"].as_array().unwrap().iter().map(|s| s["instance"].as_str().unwrap()).collect();
    assert_eq!(on, ["b", "b"], "{view}");
    for client in [&mut walker, &mut other] {
        client.send(&ClientMessage::Bye(Bye { reason: "done".into() })).await;
        assert_eq!(client.until_close().await.code, Some(close::NORMAL));
    }
    let store = b.store.clone().unwrap();
    let left = tokio::time::timeout(HANG_GUARD, async move {
        loop {
            let store = Arc::clone(&store);
            let view = tokio::task::spawn_blocking(move || store.overview()).await.unwrap().unwrap();
            if view["sessions"].as_array().unwrap().is_empty() {
                return view;
            }
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
        }
    })
    .await
    .unwrap();
    let drained = left["instances"].as_array().unwrap().iter().find(|i| i["instance"] == "a").unwrap().clone();
    assert!(!drained["stopped_ms"].is_null() && drained["alive"] == false, "{drained}");
    b.stop().await;
    int8.stop().await;
    reference.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_session_resumed_elsewhere_while_its_server_holds_it_is_stepped_by_one_server_at_a_time() {
    let Some(url) = tokio::task::spawn_blocking(|| postgres_target("cluster_fence")).await.unwrap() else { return };
    let model = "models/motionnet-int8.onnx";
    let a = Server::start_recording("a", model, Some(&url), true).await;
    let b = Server::start_recording("b", model, Some(&url), true).await;
    let (stop, stopping) = tokio::sync::watch::channel(false);

    // A session walking on b throughout, beside the move.
    let mut bystander = b.connect().await;
    let bystander_id = bystander.hello(Mode::Realtime).await.session_id;
    let bystander = tokio::spawn(walker::walk(bystander, 0, stopping.clone()));
    // The session walks on a long enough to be saved, then its client reconnects to b while its
    // first connection stays open and goes on sending inputs to a.
    let mut first = a.connect().await;
    let hello_a = first.hello(Mode::Realtime).await;
    let on_a = tokio::spawn(walker::walk(first, 0, stopping.clone()));
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    let mut second = b.connect().await;
    let resume =
        touchwalker_proto::ClientHello { resume_token: Some(hello_a.resume_token.clone()), ..hello(Mode::Realtime) };
    let asked = std::time::Instant::now();
    let resumed = second.hello_with(resume).await.unwrap();
    let waited = asked.elapsed();
    assert!(resumed.resumed && resumed.session_id == hello_a.session_id, "{resumed:?}");
    let on_b = tokio::spawn(walker::walk(second, 10_000, stopping.clone()));
    tokio::time::sleep(std::time::Duration::from_millis(1500)).await;
    let _ = stop.send(true);
    let (on_a, on_b, bystander) = (on_a.await.unwrap(), on_b.await.unwrap(), bystander.await.unwrap());
    let summary_a = a.stop().await.unwrap();
    let summary_b = b.stop().await.unwrap();

    assert_eq!(on_a.close, Some(close::TAKEN_OVER), "a lets the session go: {on_a:?}");
    let (a_last_tick, a_last_ms) = *on_a.poses.last().unwrap();
    let (b_first_tick, b_first_ms) = *on_b.poses.first().unwrap();
    println!(
        "resume on b waited {waited:?}; a's last pose tick {a_last_tick} at {a_last_ms} ms, b's first tick {b_first_tick} \
         at {b_first_ms} ms (resumed at tick {}); a wrote {summary_a:?}, b {summary_b:?}",
        resumed.pose.tick
    );
    assert!(a_last_ms <= b_first_ms, "a stepped the session after b began: {a_last_ms} > {b_first_ms} ms");
    assert!(
        resumed.pose.tick > a_last_tick,
        "b numbers its ticks after a's last ({} <= {a_last_tick})",
        resumed.pose.tick
    );
    assert_eq!((summary_a.frames_duplicate, summary_b.frames_duplicate), (0, 0), "no tick was recorded twice");
    assert_eq!((summary_a.frames_lost, summary_b.frames_lost), (0, 0), "nothing was lost");

    // The recording holds every pose either client got, each tick once, and the bystander's all.
    let url_for_check = url.clone();
    let (moved, beside) = tokio::task::spawn_blocking(move || {
        let mut client = postgres::Client::connect(&url_for_check, postgres::NoTls).unwrap();
        let ticks = |client: &mut postgres::Client, id: &str| -> Vec<i64> {
            client
                .query("SELECT tick FROM frames WHERE session_id = $1 ORDER BY tick", &[&id])
                .unwrap()
                .iter()
                .map(|r| r.get(0))
                .collect()
        };
        (ticks(&mut client, &hello_a.session_id), ticks(&mut client, &bystander_id))
    })
    .await
    .unwrap();
    for (who, walked) in [("a", &on_a), ("b", &on_b)] {
        let missing: Vec<u64> =
            walked.poses.iter().map(|(t, _)| *t).filter(|t| moved.binary_search(&(*t as i64)).is_err()).collect();
        assert!(missing.is_empty(), "poses from {who} not recorded: {missing:?}");
    }
    let beside_missing = bystander.poses.iter().filter(|(t, _)| beside.binary_search(&(*t as i64)).is_err()).count();
    assert!(
        bystander.poses.len() > 60 && beside_missing == 0,
        "the bystander lost {beside_missing} of {} frames",
        bystander.poses.len()
    );
}
