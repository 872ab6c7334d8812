//! This machine's floor for a realtime session's network work per tick: one WebSocket frame in
//! (an input, masked as a client sends it) and one out (a pose), over loopback TCP, with nothing
//! else: blocking sockets, one thread a side, no async runtime, no model. The serving side reads
//! each session's frame (header, payload, unmasking) with one `read` and writes its pose frame
//! with one `write`, as the server's network thread does at best; its CPU time per session-round
//! (from `/proc/thread-self/schedstat`, the kernel's loopback delivery included, as it is for the
//! server) is the floor `scripts/bench-load.py` puts the server's figure beside.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::Instant;

use serde::Serialize;
use touchwalker_proto::{
    AvatarInfo, ClientMessage, Encoding, Input, Pose, ServerMessage, WireFrame, encode, encode_server_message,
};

/// What one floor run measured.
#[derive(Clone, Debug, Serialize)]
pub struct FloorReport {
    /// Connections (sessions).
    pub sessions: usize,
    /// Rounds: in each, every session's input goes in and its pose out.
    pub rounds: usize,
    /// The input frame's payload (bytes).
    pub input_bytes: usize,
    /// The pose frame's payload (bytes).
    pub pose_bytes: usize,
    /// The serving side's CPU per session-round (µs): one frame read, one written.
    pub serving_cpu_us_per_session_round: f64,
    /// The client side's CPU per session-round (µs): one frame written, one read.
    pub client_cpu_us_per_session_round: f64,
    /// Wall time per round (µs).
    pub wall_us_per_round: f64,
}

/// This thread's CPU time so far (s), from the scheduler's own nanosecond count.
fn thread_cpu_secs() -> std::io::Result<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat")?;
    let ns: f64 = text
        .split_whitespace()
        .next()
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| std::io::Error::other(format!("unreadable schedstat: {text:?}")))?;
    Ok(ns / 1e9)
}

/// A pose as the server sends one for a 21-joint skeleton, and an input as the bot sends one.
fn payloads() -> anyhow::Result<(Vec<u8>, Vec<u8>)> {
    let pose = Pose {
        tick: 123_456,
        input_seq: Some(123_400),
        client_time_ms: Some(4_115_123.456),
        server_time_ms: 1_797_115_150_446,
        root_position_m: [1.234_567, 0.907_457_95, -3.210_987],
        root_rotation: [0.005_871_493, -0.005_825_277, 0.709_828_6, 0.704_325_8],
        local_rotations: vec![[0.123_456_7, -0.234_567_8, 0.345_678_9, 0.899_999_9]; 21],
        avatar: AvatarInfo { origin_m: [1.234_567, -3.210_987], heading_rad: 0.238_891_74 },
        contacts: [true, false],
        foot_heights_m: [0.098_287_515, 0.079_938_92],
        dropped_poses: 0,
        next_input_by_ms: Some(4_115_150.789),
    };
    let input = ClientMessage::Input(Input {
        seq: 123_401,
        client_time_ms: 4_115_140.123,
        left: Some([0.101_234, 0.341_234]),
        right: Some([-0.101_234, -0.261_234]),
        turn_rad: Some(0.012_345),
        frame_tick: None,
        stick: None,
    });
    let bytes = |frame: WireFrame| match frame {
        WireFrame::Binary(b) => b,
        WireFrame::Text(t) => t.into_bytes(),
    };
    Ok((
        bytes(encode(&input, Encoding::MessagePack)?),
        bytes(encode_server_message(&ServerMessage::Pose(pose), Encoding::MessagePack)?),
    ))
}

/// A binary WebSocket frame's header for `len` payload bytes, masked (a client's) or not.
fn header(len: usize, masked: bool) -> Vec<u8> {
    let mask_bit = if masked { 0x80 } else { 0 };
    let mut out = vec![0x82];
    match len {
        0..=125 => out.push(mask_bit | len as u8),
        126..=65_535 => {
            out.push(mask_bit | 126);
            out.extend_from_slice(&(len as u16).to_be_bytes());
        }
        _ => {
            out.push(mask_bit | 127);
            out.extend_from_slice(&(len as u64).to_be_bytes());
        }
    }
    out
}

/// A whole frame: header, the mask key if masked, the payload (masked with it).
fn frame(payload: &[u8], mask: Option<[u8; 4]>) -> Vec<u8> {
    let mut out = header(payload.len(), mask.is_some());
    match mask {
        Some(key) => {
            out.extend_from_slice(&key);
            out.extend(payload.iter().enumerate().map(|(i, b)| b ^ key[i % 4]));
        }
        None => out.extend_from_slice(payload),
    }
    out
}

/// Reads one frame of a known size from `stream` into `buffer` with as few reads as it takes
/// (one, when it has all arrived), parses its header and unmasks its payload; the payload's length.
fn read_frame(stream: &mut TcpStream, buffer: &mut [u8], size: usize) -> anyhow::Result<usize> {
    let mut got = 0;
    while got < size {
        let n = stream.read(&mut buffer[got..size])?;
        anyhow::ensure!(n > 0, "the peer closed");
        got += n;
    }
    let (masked, short) = (buffer[1] & 0x80 != 0, usize::from(buffer[1] & 0x7f));
    let (len, mut at) = match short {
        126 => (usize::from(u16::from_be_bytes([buffer[2], buffer[3]])), 4),
        127 => (usize::try_from(u64::from_be_bytes(buffer[2..10].try_into()?))?, 10),
        n => (n, 2),
    };
    if masked {
        let key = [buffer[at], buffer[at + 1], buffer[at + 2], buffer[at + 3]];
        at += 4;
        for (i, b) in buffer[at..at + len].iter_mut().enumerate() {
            *b ^= key[i % 4];
        }
    }
    anyhow::ensure!(at + len == size && buffer[0] == 0x82, "not the frame sent");
    Ok(len)
}

/// Runs `rounds` rounds over `sessions` loopback connections (a warm-up of a tenth first).
pub fn run(sessions: usize, rounds: usize) -> anyhow::Result<FloorReport> {
    anyhow::ensure!(sessions > 0 && rounds > 0, "--sessions and --rounds must be positive");
    let (input, pose) = payloads()?;
    let input_frame = frame(&input, Some([0x37, 0xfa, 0x21, 0x3d]));
    let pose_size = frame(&pose, None).len();
    let listener = TcpListener::bind("127.0.0.1:0")?;
    let address = listener.local_addr()?;
    let mut clients = Vec::with_capacity(sessions);
    let mut servers = Vec::with_capacity(sessions);
    for _ in 0..sessions {
        let client = TcpStream::connect(address)?;
        let (server, _) = listener.accept()?;
        client.set_nodelay(true)?;
        server.set_nodelay(true)?;
        clients.push(client);
        servers.push(server);
    }
    let warm_up = (rounds / 10).max(1);
    let input_size = input_frame.len();
    let pose_payload = pose.clone();
    let serving = std::thread::spawn(move || -> anyhow::Result<f64> {
        let mut buffer = vec![0u8; input_size.max(4096)];
        let mut out = Vec::with_capacity(pose_size);
        let mut started = 0.0;
        for round in 0..warm_up + rounds {
            if round == warm_up {
                started = thread_cpu_secs()?;
            }
            for stream in &mut servers {
                read_frame(stream, &mut buffer, input_size)?;
                // The frame is made anew each time, as the server's writer does.
                out.clear();
                out.extend_from_slice(&header(pose_payload.len(), false));
                out.extend_from_slice(&pose_payload);
                stream.write_all(&out)?;
            }
        }
        Ok(thread_cpu_secs()? - started)
    });
    let mut buffer = vec![0u8; pose_size.max(4096)];
    let (mut client_started, mut wall_started) = (0.0, Instant::now());
    for round in 0..warm_up + rounds {
        if round == warm_up {
            client_started = thread_cpu_secs()?;
            wall_started = Instant::now();
        }
        for stream in &mut clients {
            stream.write_all(&input_frame)?;
        }
        for stream in &mut clients {
            read_frame(stream, &mut buffer, pose_size)?;
        }
    }
    let client_secs = thread_cpu_secs()? - client_started;
    let wall = wall_started.elapsed().as_secs_f64();
    let serving_secs = serving.join().map_err(|_| anyhow::anyhow!("the serving thread panicked"))??;
    let per = 1e6 / (sessions * rounds) as f64;
    Ok(FloorReport {
        sessions,
        rounds,
        input_bytes: input.len(),
        pose_bytes: pose.len(),
        serving_cpu_us_per_session_round: serving_secs * per,
        client_cpu_us_per_session_round: client_secs * per,
        wall_us_per_round: wall * 1e6 / rounds as f64,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_parse_back_to_their_payload_masked_or_not() {
        for len in [5usize, 125, 126, 700, 65_535, 65_536] {
            let payload: Vec<u8> = (0..len).map(|i| (i * 7) as u8).collect();
            for mask in [None, Some([1, 2, 3, 4])] {
                let bytes = frame(&payload, mask);
                let listener = TcpListener::bind("127.0.0.1:0").unwrap();
                let mut writer = TcpStream::connect(listener.local_addr().unwrap()).unwrap();
                let (mut reader, _) = listener.accept().unwrap();
                let sent = bytes.clone();
                let thread = std::thread::spawn(move || writer.write_all(&sent).unwrap());
                let mut buffer = vec![0u8; bytes.len()];
                assert_eq!(read_frame(&mut reader, &mut buffer, bytes.len()).unwrap(), len);
                thread.join().unwrap();
                let at = bytes.len() - len;
                assert_eq!(&buffer[at..], &payload[..], "{len} bytes, mask {mask:?}");
            }
        }
    }

    #[test]
    fn a_short_run_reports_positive_costs() {
        let report = run(4, 50).unwrap();
        assert!(report.pose_bytes > 300 && report.input_bytes < 200, "{report:?}");
        assert!(report.wall_us_per_round > 0.0 && report.serving_cpu_us_per_session_round >= 0.0);
    }
}
