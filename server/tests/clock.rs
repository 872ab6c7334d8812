//! Clock probes through a real server (the scripted source, on 127.0.0.1:0): a hello that asks for
//! them gets a burst of probes; a client whose clock runs a known amount ahead echoes them, and
//! the tap carries the estimate of that offset with its uncertainty. Echoes of probes never sent,
//! answered twice, with NaN or absurd times, or from a connection that did not ask, are refused
//! with a `bad_message` naming what was wrong, and the session goes on; a hello without the field
//! gets no probe at all.

#![allow(clippy::unwrap_used)]

mod ws;

use std::time::{Duration, Instant};

use touchwalker_proto::{ClientHello, ClientMessage, ClockEcho, Encoding, EventCode, Mode, ServerMessage};
use touchwalker_server::basics::wall_ms;
use touchwalker_server::serve::clock::BURST_PROBES;
use touchwalker_server::serve::{Hooks, Tap, TapEvent};
use ws::{Client, TestServer, config, hello};

/// How far ahead the test client's clock runs (ms).
const AHEAD_MS: f64 = 86_400_000.0 + 1234.5;

/// The next probe (poses and pings in between skipped).
async fn next_probe(client: &mut Client) -> touchwalker_proto::ClockProbe {
    loop {
        match client.recv().await {
            ServerMessage::ClockProbe(probe) => return probe,
            ServerMessage::Pose(_) => {}
            other => panic!("expected a probe, got {other:?}"),
        }
    }
}

/// The next event (poses and probes in between skipped).
async fn next_event(client: &mut Client) -> touchwalker_proto::Event {
    loop {
        match client.recv().await {
            ServerMessage::Event(e) => return e,
            ServerMessage::Pose(_) | ServerMessage::ClockProbe(_) => {}
            other => panic!("expected an event, got {other:?}"),
        }
    }
}

#[tokio::test]
async fn echoed_probes_give_the_offset_of_the_clients_clock_and_bad_echoes_are_refused() {
    let (tap, events) = Tap::channel(8192);
    let server = TestServer::start_scripted(config(), Hooks { tap: Some(tap) }).await;
    let mut client = server.connect(Encoding::MessagePack).await;
    let session = client.hello_with(ClientHello { clock_probes: true, ..hello(Mode::Realtime) }).await.unwrap();

    let echo = |probe: u64, client_time_ms: f64| ClientMessage::ClockEcho(ClockEcho { probe, client_time_ms });
    let mut first = None;
    for _ in 0..BURST_PROBES {
        let probe = next_probe(&mut client).await;
        first.get_or_insert(probe.probe);
        assert!((probe.server_time_ms - wall_ms()).abs() < 1000.0, "the probe carries the server's clock");
        client.send(&echo(probe.probe, wall_ms() + AHEAD_MS)).await;
    }
    for (bad, why) in [
        (echo(first.unwrap(), wall_ms()), "answered already"),
        (echo(999, 5.0), "probe 999, which this connection never sent"),
        (echo(1, f64::NAN), "client_time_ms is NaN"),
        (echo(1, 1e300), "beyond"),
    ] {
        // MessagePack carries NaN (JSON could not).
        client.send(&bad).await;
        let e = next_event(&mut client).await;
        assert_eq!(e.code, EventCode::BadMessage, "{e:?}");
        assert!(e.message.contains(why), "{why}: {}", e.message);
    }

    // The burst's window is recorded: the offset within its uncertainty (a loopback round trip).
    let started = Instant::now();
    let estimate = loop {
        match events.recv_timeout(Duration::from_secs(10)).unwrap() {
            TapEvent::ClockOffset { session_id, estimate } if session_id == session.session_id => break estimate,
            _ => assert!(started.elapsed() < Duration::from_secs(20), "no clock estimate on the tap"),
        }
    };
    assert_eq!(estimate.probes, BURST_PROBES);
    assert!(estimate.uncertainty_ms < 50.0, "{estimate:?}");
    assert!((estimate.offset_ms - AHEAD_MS).abs() <= estimate.uncertainty_ms + 0.5, "{estimate:?}");

    // A hello without the field gets no probe; its echo is refused, naming why.
    let mut plain = server.connect(Encoding::Json).await;
    plain.hello(Mode::Lockstep).await;
    plain.send(&echo(1, 5.0)).await;
    let e = plain.recv_event().await;
    assert!(e.message.contains("did not ask for clock probes"), "{}", e.message);
    drop((client, plain));
    server.shutdown().await.unwrap();
}
