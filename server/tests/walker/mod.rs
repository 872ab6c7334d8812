//! A realtime walker for the isolation tests: sends the synthetic walk's inputs at 30 Hz on one
//! half of the connection and keeps every pose it gets on the other, until told to stop (then
//! it says bye) or the server closes the connection.

#![allow(dead_code, clippy::unwrap_used)]

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use tokio::sync::watch;
use tokio_tungstenite::tungstenite::Message;
use touchwalker_proto::{Bye, ClientMessage, Encoding, ServerMessage, WireFrame};
use touchwalker_server::runtime::synthetic::SyntheticWalk;

use super::ws::{Client, walk_input};

/// What a walker saw.
#[derive(Debug, Default)]
pub struct Walked {
    /// Every pose's tick and server time (ms), in arrival order.
    pub poses: Vec<(u64, u64)>,
    /// Every event's code and message.
    pub events: Vec<(String, String)>,
    /// The close code, if the server closed.
    pub close: Option<u16>,
}

fn frame(message: &ClientMessage, encoding: Encoding) -> Message {
    match touchwalker_proto::encode(message, encoding).unwrap() {
        WireFrame::Text(t) => Message::Text(t.into()),
        WireFrame::Binary(b) => Message::Binary(b.into()),
    }
}

/// Walks on `client` (after its hello, with its inputs numbered after `last_seq`) until `stop`
/// turns true (then bye) or the connection ends.
pub async fn walk(client: Client, last_seq: u64, mut stop: watch::Receiver<bool>) -> Walked {
    let encoding = client.encoding;
    let (mut sink, mut stream) = client.ws.split();
    let sender = tokio::spawn(async move {
        let synthetic = SyntheticWalk::default();
        let mut every = tokio::time::interval(Duration::from_secs_f64(1.0 / 30.0));
        let mut seq = last_seq;
        loop {
            tokio::select! {
                _ = every.tick() => {
                    seq += 1;
                    if sink.send(frame(&walk_input(&synthetic, seq, seq), encoding)).await.is_err() {
                        return;
                    }
                }
                _ = async { stop.wait_for(|s| *s).await.map(|_| ()) } => {
                    let bye = ClientMessage::Bye(Bye { reason: "done".into() });
                    let _ = sink.send(frame(&bye, encoding)).await;
                    return;
                }
            }
        }
    });
    let mut walked = Walked::default();
    while let Some(item) = stream.next().await {
        let wire = match item {
            Ok(Message::Text(t)) => WireFrame::Text(t.as_str().to_owned()),
            Ok(Message::Binary(b)) => WireFrame::Binary(b.to_vec()),
            Ok(Message::Close(close)) => {
                walked.close = close.map(|c| u16::from(c.code));
                break;
            }
            Ok(_) => continue,
            Err(_) => break,
        };
        match touchwalker_proto::decode::<ServerMessage>(&wire, encoding).unwrap() {
            ServerMessage::Pose(p) => walked.poses.push((p.tick, p.server_time_ms)),
            ServerMessage::Event(e) => walked.events.push((e.code.as_str().to_owned(), e.message)),
            _ => {}
        }
    }
    sender.abort();
    walked
}
