//! The protocol client without I/O: it makes the frames a client sends (hello, inputs, bye) and
//! reads the frames the server sends, keeping what a session needs across connections (the
//! resume token, input sequence numbers, the skeleton), answering the server's clock probes and
//! measuring input-to-pose latency. The
//! native transport ([`crate::native`]) and the browser's WebSocket both drive it, so one piece of
//! code speaks `docs/protocol.md` everywhere.

use std::collections::VecDeque;

use touchwalker_proto::{
    ClientHello, ClientMessage, ClockEcho, CodecError, Condition, Encoding, Event, EventCode, Input, Mode,
    PROTOCOL_VERSION, Pose, Secret, ServerHello, ServerMessage, WireFrame, codec,
};

use crate::input::FeetInput;

/// Who the client is and how its session runs; fixed for the client's life.
#[derive(Clone, Debug, PartialEq)]
pub struct ClientConfig {
    /// The encoding (picks the WebSocket subprotocol).
    pub encoding: Encoding,
    /// The study token, when the server requires one.
    pub token: Option<String>,
    /// What the client is, for the server's logs.
    pub client: String,
    /// The study's participant label.
    pub participant: Option<String>,
    /// A free label for the session (condition, trial).
    pub session_label: Option<String>,
    /// Realtime (server clock) or lockstep (one pose per input).
    pub mode: Mode,
    /// The study condition asked for in the hello: TouchWalker (feet, [`ProtocolClient::input_frame`])
    /// or the joystick baseline (a movement stick, [`ProtocolClient::stick_frame`]).
    pub condition: Condition,
    /// Whether the hello asks the server to probe the clock of `now_ms` and inputs'
    /// `client_time_ms` (answered in [`ProtocolClient::receive`]); off for a client whose clock
    /// is not a real one (a lockstep bot's simulated time).
    pub clock_probes: bool,
}

impl ClientConfig {
    /// A realtime MessagePack client called `client`, no token, no labels.
    pub fn new(client: impl Into<String>) -> Self {
        Self {
            encoding: Encoding::MessagePack,
            token: None,
            client: client.into(),
            participant: None,
            session_label: None,
            mode: Mode::Realtime,
            condition: Condition::Touchwalker,
            clock_probes: true,
        }
    }
}

/// Where the client stands.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// No connection, or one that has not sent its hello yet.
    Disconnected,
    /// The hello is sent; waiting for the server's.
    AwaitingHello,
    /// In a session: inputs may be sent.
    Ready,
    /// The session ended for good (bye either way, or a refusal); make a new client to start again.
    Ended,
}

/// What a server frame amounted to.
#[derive(Clone, Debug, PartialEq)]
pub enum Received {
    /// The server accepted the hello; `resumed` when it continues the earlier session.
    Hello {
        /// Whether the session continues.
        resumed: bool,
    },
    /// A pose; the latest is also kept in [`ProtocolClient::pose`].
    Pose {
        /// Input-to-pose latency (ms) of the first pose that applied a new input, else `None`.
        latency_ms: Option<f64>,
    },
    /// An error or notice. A refusal (`code.close_code()` is `Some`) ends the session unless it
    /// was an unknown resume token: then the next hello starts a new session.
    Event(Event),
    /// The server ended the session.
    Bye(String),
    /// A probe of this client's clock: send `reply` (its echo, stamped with the `now_ms` the
    /// probe was read at) at once, before anything else queued.
    ClockProbe {
        /// The `clock_echo` frame.
        reply: WireFrame,
    },
    /// A pose (or probe) that was on its way when this client said bye: nothing to do.
    AfterBye,
}

/// A frame the client cannot use, or a call that makes no sense now.
#[derive(Debug, thiserror::Error)]
pub enum ProtocolError {
    /// The frame did not decode.
    #[error("undecodable server frame: {0}")]
    Codec(#[from] CodecError),
    /// A message in the wrong phase (e.g. a pose before the hello).
    #[error("unexpected {message} from the server while {phase:?}")]
    Unexpected {
        /// What came.
        message: &'static str,
        /// Where the client stood.
        phase: Phase,
    },
    /// The server speaks another protocol version.
    #[error("the server speaks protocol {server}, this client {PROTOCOL_VERSION}")]
    Version {
        /// The server's version.
        server: u32,
    },
    /// A mark the server would refuse (it names the field).
    #[error("mark not sent: {0}")]
    BadMark(String),
    /// A move the server would refuse (it names the field).
    #[error("move not sent: {0}")]
    BadMove(String),
    /// The clock a probe was to be answered with is not one the server accepts.
    #[error("clock probe not answered: {0}")]
    BadClock(String),
    /// An input was asked for outside a session.
    #[error("cannot send input while {0:?}: wait for the server's hello")]
    NotReady(Phase),
    /// An input held a non-finite number.
    #[error("input not sent: {0} is not a finite number")]
    NotFinite(&'static str),
    /// The server opened a session of another condition than the hello asked for (a server from
    /// before conditions existed ignores the field).
    #[error("the hello asked for the {asked} condition, the server opened a {got} session")]
    Condition {
        /// What the hello asked for.
        asked: Condition,
        /// What the server said it opened.
        got: Condition,
    },
    /// An input of the other condition's kind (feet in a joystick session, a stick in a
    /// TouchWalker one), or a stick outside the unit disk.
    #[error("input not sent: {0}")]
    WrongInput(String),
}

/// How many sent inputs are remembered for latency (older ones are forgotten unmeasured).
const PENDING_INPUTS: usize = 256;

/// One client's side of the protocol, across reconnections.
#[derive(Debug)]
pub struct ProtocolClient {
    config: ClientConfig,
    phase: Phase,
    hello: Option<ServerHello>,
    resume_token: Option<Secret>,
    next_seq: u64,
    pose: Option<Pose>,
    /// Sequence numbers sent and not yet seen applied in a pose, oldest first.
    pending: VecDeque<u64>,
}

impl ProtocolClient {
    /// A client that has not connected yet.
    pub fn new(config: ClientConfig) -> Self {
        Self {
            config,
            phase: Phase::Disconnected,
            hello: None,
            resume_token: None,
            next_seq: 1,
            pose: None,
            pending: VecDeque::new(),
        }
    }

    /// The configuration.
    pub fn config(&self) -> &ClientConfig {
        &self.config
    }

    /// Where the client stands.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The server's latest hello (skeleton, limits, tick rate), once a session is open.
    pub fn server(&self) -> Option<&ServerHello> {
        self.hello.as_ref()
    }

    /// The newest pose.
    pub fn pose(&self) -> Option<&Pose> {
        self.pose.as_ref()
    }

    /// The sequence number the next input gets.
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// Whether the next hello resumes a session.
    pub fn can_resume(&self) -> bool {
        self.resume_token.is_some()
    }

    /// The first frame of a new connection: a hello that resumes the session if there is one.
    pub fn hello_frame(&mut self) -> Result<WireFrame, CodecError> {
        let hello = ClientHello {
            protocol: PROTOCOL_VERSION,
            token: self.config.token.clone().map(Secret::new),
            client: self.config.client.clone(),
            participant: self.config.participant.clone(),
            session_label: self.config.session_label.clone(),
            mode: self.config.mode,
            resume_token: self.resume_token.clone(),
            condition: (self.config.condition != Condition::Touchwalker).then_some(self.config.condition),
            clock_probes: self.config.clock_probes,
        };
        self.phase = Phase::AwaitingHello;
        codec::encode(&ClientMessage::Hello(hello), self.config.encoding)
    }

    /// The frame carrying one input, stamped with the next sequence number and `client_time_ms`
    /// (the caller's clock, echoed in the pose that applies it).
    pub fn input_frame(&mut self, input: &FeetInput, client_time_ms: f64) -> Result<WireFrame, ProtocolError> {
        if self.phase != Phase::Ready {
            return Err(ProtocolError::NotReady(self.phase));
        }
        let finite = |v: Option<glam::Vec2>, name| match v {
            Some(p) if !p.is_finite() => Err(ProtocolError::NotFinite(name)),
            _ => Ok(v.map(|p| [p.x, p.y])),
        };
        if self.config.condition != Condition::Touchwalker {
            return Err(ProtocolError::WrongInput(
                "a joystick session moves by its stick (stick_frame), not feet".into(),
            ));
        }
        let left = finite(input.feet[0], "the left foot position")?;
        let right = finite(input.feet[1], "the right foot position")?;
        self.input_message(left, right, None, input.turn_rad, client_time_ms)
    }

    /// The frame carrying one input of a joystick session: the movement stick's deflection
    /// (unit disk; x toward the avatar's right, y toward its front, as on screen) and the facing
    /// turn, stamped like [`Self::input_frame`].
    pub fn stick_frame(
        &mut self,
        stick: glam::Vec2,
        turn_rad: Option<f32>,
        client_time_ms: f64,
    ) -> Result<WireFrame, ProtocolError> {
        if self.phase != Phase::Ready {
            return Err(ProtocolError::NotReady(self.phase));
        }
        if self.config.condition != Condition::Joystick {
            return Err(ProtocolError::WrongInput(
                "a touchwalker session moves by its feet (input_frame), not a stick".into(),
            ));
        }
        if !stick.is_finite() {
            return Err(ProtocolError::NotFinite("the movement stick"));
        }
        if stick.length() > 1.0 + 1e-3 {
            return Err(ProtocolError::WrongInput(format!("the stick {stick} is outside the unit disk")));
        }
        self.input_message(None, None, Some([stick.x, stick.y]), turn_rad, client_time_ms)
    }

    fn input_message(
        &mut self,
        left: Option<[f32; 2]>,
        right: Option<[f32; 2]>,
        stick: Option<[f32; 2]>,
        turn_rad: Option<f32>,
        client_time_ms: f64,
    ) -> Result<WireFrame, ProtocolError> {
        if turn_rad.is_some_and(|f| !f.is_finite()) {
            return Err(ProtocolError::NotFinite("the facing target"));
        }
        if !client_time_ms.is_finite() {
            return Err(ProtocolError::NotFinite("client_time_ms"));
        }
        let seq = self.next_seq;
        let message =
            ClientMessage::Input(Input { seq, client_time_ms, left, right, turn_rad, frame_tick: None, stick });
        let frame = codec::encode(&message, self.config.encoding)?;
        self.next_seq += 1;
        if self.pending.len() == PENDING_INPUTS {
            self.pending.pop_front();
        }
        self.pending.push_back(seq);
        Ok(frame)
    }

    /// The frame carrying a labelled mark for the session's recording (task and stage markers,
    /// questionnaire answers; `docs/recording.md`), checked as the server checks it.
    pub fn mark_frame(&self, mark: &touchwalker_proto::Mark) -> Result<WireFrame, ProtocolError> {
        if self.phase != Phase::Ready {
            return Err(ProtocolError::NotReady(self.phase));
        }
        mark.validate().map_err(ProtocolError::BadMark)?;
        Ok(codec::encode(&ClientMessage::Mark(mark.clone()), self.config.encoding)?)
    }

    /// The frame asking the server to move the avatar (a scene's reset or push), checked as the
    /// server checks it.
    pub fn move_frame(&self, wire: &touchwalker_proto::Move) -> Result<WireFrame, ProtocolError> {
        if self.phase != Phase::Ready {
            return Err(ProtocolError::NotReady(self.phase));
        }
        wire.validate().map_err(ProtocolError::BadMove)?;
        Ok(codec::encode(&ClientMessage::Move(wire.clone()), self.config.encoding)?)
    }

    /// The frame ending the session for good; the client is [`Phase::Ended`] afterwards.
    pub fn bye_frame(&mut self, reason: &str) -> Result<WireFrame, CodecError> {
        self.end();
        codec::encode(&ClientMessage::Bye(touchwalker_proto::Bye { reason: reason.into() }), self.config.encoding)
    }

    /// The connection is gone (dropped or closed by the server): the next hello resumes.
    pub fn disconnected(&mut self) {
        if self.phase != Phase::Ended {
            self.phase = Phase::Disconnected;
        }
    }

    /// Reads one server frame; `now_ms` is the caller's clock, the one inputs were stamped with.
    pub fn receive(&mut self, frame: WireFrame, now_ms: f64) -> Result<Received, ProtocolError> {
        let message: ServerMessage = codec::decode(&frame, self.config.encoding)?;
        match message {
            ServerMessage::Hello(hello) => {
                if self.phase != Phase::AwaitingHello {
                    return Err(ProtocolError::Unexpected { message: "hello", phase: self.phase });
                }
                if hello.protocol != PROTOCOL_VERSION {
                    self.end();
                    return Err(ProtocolError::Version { server: hello.protocol });
                }
                if hello.condition != self.config.condition {
                    self.end();
                    return Err(ProtocolError::Condition { asked: self.config.condition, got: hello.condition });
                }
                if let Some(seq) = hello.last_input_seq {
                    self.next_seq = self.next_seq.max(seq + 1);
                }
                self.resume_token = Some(hello.resume_token.clone());
                self.pose = Some(hello.pose.clone());
                let resumed = hello.resumed;
                self.hello = Some(*hello);
                self.phase = Phase::Ready;
                Ok(Received::Hello { resumed })
            }
            ServerMessage::Pose(_) | ServerMessage::ClockProbe(_) if self.phase == Phase::Ended => {
                Ok(Received::AfterBye)
            }
            ServerMessage::ClockProbe(probe) => {
                if self.phase != Phase::Ready || !self.config.clock_probes {
                    return Err(ProtocolError::Unexpected { message: "clock probe", phase: self.phase });
                }
                let echo = ClockEcho { probe: probe.probe, client_time_ms: now_ms };
                echo.validate().map_err(ProtocolError::BadClock)?;
                let reply = codec::encode(&ClientMessage::ClockEcho(echo), self.config.encoding)?;
                Ok(Received::ClockProbe { reply })
            }
            ServerMessage::Pose(pose) => {
                if self.phase != Phase::Ready {
                    return Err(ProtocolError::Unexpected { message: "pose", phase: self.phase });
                }
                let latency_ms = self.first_application(&pose).map(|sent_ms| now_ms - sent_ms);
                self.pose = Some(pose);
                Ok(Received::Pose { latency_ms })
            }
            ServerMessage::Event(event) => {
                match event.code {
                    EventCode::UnknownResumeToken => {
                        // The old session is gone; the next hello opens a new one.
                        self.resume_token = None;
                        self.hello = None;
                        self.pending.clear();
                        self.phase = Phase::Disconnected;
                    }
                    code if code.close_code().is_some() && code != EventCode::IdleTimeout => self.end(),
                    _ => {}
                }
                Ok(Received::Event(event))
            }
            ServerMessage::Bye(bye) => {
                self.end();
                Ok(Received::Bye(bye.reason))
            }
        }
    }

    /// The send time of the input `pose` applied, if this is the first pose to apply it.
    fn first_application(&mut self, pose: &Pose) -> Option<f64> {
        let seq = pose.input_seq?;
        while self.pending.front().is_some_and(|&s| s < seq) {
            self.pending.pop_front();
        }
        if self.pending.front() == Some(&seq) {
            self.pending.pop_front();
            return pose.client_time_ms;
        }
        None
    }

    fn end(&mut self) {
        self.phase = Phase::Ended;
        self.resume_token = None;
        self.pending.clear();
    }
}

/// Feeds a run of frames from an untrusted server to a fresh client after its hello: the first
/// byte picks the encoding (even: JSON, odd: MessagePack), 0xFF separates frames, a resumable
/// client says hello again. What the `server_message` fuzz target and its regression replay run;
/// every frame gets a value or an error, never a panic.
pub fn feed_untrusted_frames(data: &[u8]) {
    let Some((&pick, rest)) = data.split_first() else { return };
    let encoding = if pick & 1 == 0 { Encoding::Json } else { Encoding::MessagePack };
    let mut client = ProtocolClient::new(ClientConfig { encoding, ..ClientConfig::new("fuzz") });
    let _ = client.hello_frame();
    for (i, part) in rest.split(|&b| b == 0xFF).enumerate() {
        let frame = match encoding {
            Encoding::Json => WireFrame::Text(String::from_utf8_lossy(part).into_owned()),
            Encoding::MessagePack => WireFrame::Binary(part.to_vec()),
        };
        let _ = client.receive(frame, i as f64 * 33.0);
        if client.can_resume() {
            let _ = client.hello_frame();
        }
    }
}

#[cfg(test)]
mod tests {
    use glam::Vec2;
    use touchwalker_proto::{AvatarInfo, Limits, ModelInfo, SkeletonInfo};

    use super::*;

    fn pose(tick: u64, input: Option<(u64, f64)>) -> Pose {
        Pose {
            tick,
            input_seq: input.map(|i| i.0),
            client_time_ms: input.map(|i| i.1),
            server_time_ms: 0,
            root_position_m: [0.0, 0.9, 0.0],
            root_rotation: [0.0, 0.0, 0.0, 1.0],
            local_rotations: vec![[0.0, 0.0, 0.0, 1.0]],
            avatar: AvatarInfo { origin_m: [0.0, 0.0], heading_rad: 0.0 },
            contacts: [true, true],
            foot_heights_m: [0.0, 0.0],
            dropped_poses: 0,
            next_input_by_ms: None,
        }
    }

    fn server_hello(resumed: bool, last_input_seq: Option<u64>, token: &str) -> ServerMessage {
        ServerMessage::Hello(Box::new(ServerHello {
            protocol: PROTOCOL_VERSION,
            session_id: "s1".into(),
            resume_token: Secret::new(token),
            resumed,
            mode: Mode::Realtime,
            condition: Condition::Touchwalker,
            tick_hz: 30.0,
            model: ModelInfo { name: "m".into(), hash: "h".into() },
            skeleton: SkeletonInfo {
                names: vec!["Hips".into()],
                parents: vec![-1],
                offsets_m: vec![[0.0; 3]],
                hips: [0, 0],
                feet: [0, 0],
                toes: [0, 0],
            },
            limits: Limits {
                max_message_bytes: 16384,
                max_foot_distance_m: 1.5,
                max_turn_rad_per_tick: 0.2,
                heartbeat_secs: 5.0,
                idle_timeout_secs: 30.0,
                resume_grace_secs: 60.0,
            },
            last_input_seq,
            pose: pose(0, None),
            stick_speeds_m_per_s: None,
        }))
    }

    fn frame(message: &ServerMessage) -> WireFrame {
        codec::encode(message, Encoding::MessagePack).unwrap()
    }

    fn sent(frame: &WireFrame) -> ClientMessage {
        codec::decode(frame, Encoding::MessagePack).unwrap()
    }

    fn walk_input() -> FeetInput {
        FeetInput { feet: [Some(Vec2::new(0.1, 0.2)), None], turn_rad: Some(0.1) }
    }

    #[test]
    fn marks_are_checked_before_they_are_sent() {
        let client = ready_client();
        let mark = touchwalker_proto::Mark {
            label: "sus.q3".into(),
            data: Some(serde_json::json!(4)),
            client_time_ms: Some(12.5),
        };
        assert_eq!(sent(&client.mark_frame(&mark).unwrap()), ClientMessage::Mark(mark.clone()));
        let bad = touchwalker_proto::Mark { label: "two words".into(), ..mark };
        let Err(ProtocolError::BadMark(why)) = client.mark_frame(&bad) else { panic!("refused") };
        assert!(why.contains("label"), "{why}");
    }

    fn ready_client() -> ProtocolClient {
        let mut client = ProtocolClient::new(ClientConfig::new("test"));
        client.hello_frame().unwrap();
        client.receive(frame(&server_hello(false, None, "t1")), 0.0).unwrap();
        client
    }

    #[test]
    fn inputs_wait_for_the_hello_and_carry_increasing_sequence_numbers() {
        let mut client = ProtocolClient::new(ClientConfig::new("test"));
        assert!(matches!(client.input_frame(&walk_input(), 0.0), Err(ProtocolError::NotReady(Phase::Disconnected))));
        let mark = touchwalker_proto::Mark { label: "task:start".into(), data: None, client_time_ms: None };
        assert!(matches!(client.mark_frame(&mark), Err(ProtocolError::NotReady(Phase::Disconnected))));
        let ClientMessage::Hello(hello) = sent(&client.hello_frame().unwrap()) else { panic!("not a hello") };
        assert_eq!((hello.protocol, hello.resume_token), (PROTOCOL_VERSION, None));
        assert_eq!(
            client.receive(frame(&server_hello(false, None, "t1")), 0.0).unwrap(),
            Received::Hello { resumed: false }
        );
        let seqs: Vec<u64> = (0..3)
            .map(|i| match sent(&client.input_frame(&walk_input(), f64::from(i)).unwrap()) {
                ClientMessage::Input(input) => {
                    assert_eq!((input.left, input.right, input.turn_rad), (Some([0.1, 0.2]), None, Some(0.1)));
                    input.seq
                }
                other => panic!("not an input: {other:?}"),
            })
            .collect();
        assert_eq!(seqs, [1, 2, 3]);
    }

    #[test]
    fn a_joystick_client_asks_for_its_condition_and_sends_sticks_not_feet() {
        let config = ClientConfig { condition: Condition::Joystick, ..ClientConfig::new("test") };
        let mut client = ProtocolClient::new(config.clone());
        let ClientMessage::Hello(hello) = sent(&client.hello_frame().unwrap()) else { panic!("not a hello") };
        assert_eq!(hello.condition, Some(Condition::Joystick));
        let err = client.receive(frame(&server_hello(false, None, "t1")), 0.0).unwrap_err();
        assert!(matches!(err, ProtocolError::Condition { asked: Condition::Joystick, got: Condition::Touchwalker }));
        let mut client = ProtocolClient::new(config);
        client.hello_frame().unwrap();
        let ServerMessage::Hello(mut hello) = server_hello(false, None, "t1") else { unreachable!() };
        hello.condition = Condition::Joystick;
        client.receive(frame(&ServerMessage::Hello(hello)), 0.0).unwrap();
        let ClientMessage::Input(input) = sent(&client.stick_frame(Vec2::new(0.0, 0.5), Some(0.1), 0.0).unwrap())
        else {
            panic!("not an input")
        };
        assert_eq!((input.left, input.right, input.stick, input.turn_rad), (None, None, Some([0.0, 0.5]), Some(0.1)));
        assert!(matches!(client.input_frame(&walk_input(), 0.0), Err(ProtocolError::WrongInput(_))));
        assert!(matches!(client.stick_frame(Vec2::new(1.0, 1.0), None, 0.0), Err(ProtocolError::WrongInput(_))));
        let ClientMessage::Hello(plain) = sent(&ready_client().hello_frame().unwrap()) else { panic!("not a hello") };
        assert_eq!(plain.condition, None, "a touchwalker hello leaves the field out, as old clients do");
    }

    #[test]
    fn latency_is_measured_once_per_input_from_its_first_pose() {
        let mut client = ready_client();
        client.input_frame(&walk_input(), 100.0).unwrap();
        client.input_frame(&walk_input(), 133.0).unwrap();
        let latency = |client: &mut ProtocolClient, tick, input, now| match client
            .receive(frame(&ServerMessage::Pose(pose(tick, input))), now)
        {
            Ok(Received::Pose { latency_ms }) => latency_ms,
            other => panic!("{other:?}"),
        };
        // Realtime: input 1 is skipped by the tick (2 is newer), then 2 is applied twice.
        assert_eq!(latency(&mut client, 1, Some((2, 133.0)), 150.0), Some(17.0));
        assert_eq!(latency(&mut client, 2, Some((2, 133.0)), 183.0), None);
        assert_eq!(latency(&mut client, 3, None, 190.0), None);
        assert_eq!(client.pose().map(|p| p.tick), Some(3));
    }

    #[test]
    fn a_reconnection_resumes_and_continues_the_sequence() {
        let mut client = ready_client();
        for _ in 0..5 {
            client.input_frame(&walk_input(), 0.0).unwrap();
        }
        client.disconnected();
        assert_eq!(client.phase(), Phase::Disconnected);
        let ClientMessage::Hello(hello) = sent(&client.hello_frame().unwrap()) else { panic!("not a hello") };
        assert_eq!(hello.resume_token.as_ref().map(Secret::expose), Some("t1"));
        // The server saw inputs up to 7 (say, from an earlier run of this session).
        client.receive(frame(&server_hello(true, Some(7), "t2")), 0.0).unwrap();
        let ClientMessage::Input(input) = sent(&client.input_frame(&walk_input(), 0.0).unwrap()) else {
            panic!("not an input")
        };
        assert_eq!(input.seq, 8);
        client.disconnected();
        let ClientMessage::Hello(hello) = sent(&client.hello_frame().unwrap()) else { panic!("not a hello") };
        assert_eq!(hello.resume_token.as_ref().map(Secret::expose), Some("t2"), "the newest token is used");
    }

    #[test]
    fn an_unknown_resume_token_makes_the_next_hello_start_a_new_session() {
        let mut client = ready_client();
        client.disconnected();
        client.hello_frame().unwrap();
        let refusal = Event { code: EventCode::UnknownResumeToken, message: "expired".into(), seq: None };
        client.receive(frame(&ServerMessage::Event(refusal)), 0.0).unwrap();
        assert!(!client.can_resume());
        let ClientMessage::Hello(hello) = sent(&client.hello_frame().unwrap()) else { panic!("not a hello") };
        assert_eq!(hello.resume_token, None);
    }

    #[test]
    fn bad_frames_and_inputs_are_refused_with_what_was_wrong() {
        let mut client = ready_client();
        let nan = FeetInput { feet: [None, Some(Vec2::new(f32::NAN, 0.0))], turn_rad: None };
        let error = client.input_frame(&nan, 0.0).unwrap_err().to_string();
        assert!(error.contains("right foot"), "{error}");
        let error = client.receive(WireFrame::Text("{}".into()), 0.0).unwrap_err().to_string();
        assert!(error.contains("undecodable"), "{error}");
        let error = client.receive(frame(&server_hello(false, None, "x")), 0.0).unwrap_err().to_string();
        assert!(error.contains("unexpected hello"), "{error}");
        let bye = ServerMessage::Bye(touchwalker_proto::Bye { reason: "shutdown".into() });
        assert_eq!(client.receive(frame(&bye), 0.0).unwrap(), Received::Bye("shutdown".into()));
        assert_eq!(client.phase(), Phase::Ended);
        assert!(!client.can_resume());
    }

    #[test]
    fn a_clock_probe_is_echoed_with_the_time_it_was_read_at() {
        let ClientMessage::Hello(hello) = sent(&ProtocolClient::new(ClientConfig::new("t")).hello_frame().unwrap())
        else {
            panic!("not a hello")
        };
        assert!(hello.clock_probes, "the client asks for probes");
        let mut client = ProtocolClient::new(ClientConfig::new("test"));
        client.hello_frame().unwrap();
        let probe = ServerMessage::ClockProbe(touchwalker_proto::ClockProbe { probe: 4, server_time_ms: 1.0e12 });
        let early = client.receive(frame(&probe), 5.0).unwrap_err().to_string();
        assert!(early.contains("unexpected clock probe"), "{early}");
        client.receive(frame(&server_hello(false, None, "t1")), 0.0).unwrap();
        let Received::ClockProbe { reply } = client.receive(frame(&probe), 1234.5).unwrap() else {
            panic!("a probe asks for a reply")
        };
        assert_eq!(sent(&reply), ClientMessage::ClockEcho(ClockEcho { probe: 4, client_time_ms: 1234.5 }));
        let bad = client.receive(frame(&probe), f64::NAN).unwrap_err().to_string();
        assert!(bad.contains("client_time_ms is NaN"), "{bad}");
        client.bye_frame("done").unwrap();
        assert_eq!(client.receive(frame(&probe), 2000.0).unwrap(), Received::AfterBye);
    }

    #[test]
    fn a_pose_in_flight_past_the_clients_bye_is_no_error() {
        let mut client = ready_client();
        client.bye_frame("study step done").unwrap();
        let late = client.receive(frame(&ServerMessage::Pose(pose(1, None))), 0.0).unwrap();
        assert_eq!(late, Received::AfterBye);
    }
}
