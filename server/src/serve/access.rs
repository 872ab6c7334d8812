//! Who may do what: a hello's token (the study token opens any session; a participant token
//! opens and resumes only its participant's), the admin token the admin surface (`/metrics`)
//! asks for, and the per-address books of failed token attempts that refuse an address guessing
//! tokens (one for session and participant tokens, one for the admin token, so a participant
//! page's lockout never locks the dashboard out). Every comparison is constant time
//! ([`Secret::matches`]); no token is ever logged.

use std::collections::HashMap;
use std::net::IpAddr;
use std::sync::Mutex;
use std::time::Duration;

use tokio::time::Instant;
use touchwalker_proto::Secret;

use super::config::Config;
use super::link::lock;

/// How long the failed attempts of an address count.
pub(crate) const FAILURE_WINDOW: Duration = Duration::from_secs(60);

/// What a hello's token allows.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) enum Grant {
    /// No token is configured (loopback only) or the study token: any session.
    Any,
    /// A participant token: only sessions of this participant.
    Participant(String),
}

/// Why a token was refused (the message a client gets; it never holds a token).
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Denied {
    /// None was sent where one is required.
    Missing,
    /// It matches no configured token.
    Wrong,
    /// It is no configured token and no participant link this server knows (with a study
    /// running: a guess, a mistyped link, or a link from another recording).
    UnknownLink,
    /// A participant link this server issued and then made void (the study ended, a new link
    /// was given): not a guess, so it never counts toward the failed attempts.
    Void(String),
    /// A participant token with another participant's label in the hello.
    OtherParticipant { token_for: String, asked: String },
}

impl Denied {
    /// What the client is told.
    pub fn message(&self) -> String {
        match self {
            Self::Missing => "this server requires a study token in the hello (`token`)".into(),
            Self::Wrong => "the study token is wrong".into(),
            Self::UnknownLink => "this link's token is not known to this server: open the whole link again, or ask \
                                  the experimenter for a new link"
                .into(),
            Self::Void(why) => format!("this link no longer works ({why}): ask the experimenter for a new link"),
            Self::OtherParticipant { token_for, asked } => format!(
                "this participant token is for participant `{token_for}`, the hello names `{asked}`; \
                 it opens and resumes only {token_for}'s sessions"
            ),
        }
    }

    /// Whether this refusal counts toward the address's failed attempts (a void link does not:
    /// it was valid once, and a page showing it is no guesser).
    pub fn counts_as_failure(&self) -> bool {
        !matches!(self, Self::Void(_))
    }
}

/// What a participant book knows of a token.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum TokenCheck {
    /// A valid link of this participant.
    Valid(String),
    /// A link this book issued and then voided; why, in the participant's words.
    Void(String),
    /// Not a token this book issued.
    Unknown,
}

/// Participant tokens issued by a study (`crate::study`): whose a token is, if it is one of
/// them, and whether it is still valid.
pub trait ParticipantBook: Send + Sync {
    /// What this book knows of `token`.
    fn check(&self, token: &Secret) -> TokenCheck;
}

/// The tokens a server was configured with.
pub(crate) struct Tokens {
    study: Option<Secret>,
    participants: Vec<(String, Secret)>,
    admin: Option<Secret>,
    /// Participant tokens issued at run time.
    book: Option<std::sync::Arc<dyn ParticipantBook>>,
}

impl Tokens {
    /// The configured tokens (entries already checked by [`Config::validate`]).
    pub fn new(config: &Config) -> Self {
        let participants = config
            .participant_tokens
            .iter()
            .filter_map(|entry| entry.expose().split_once(':'))
            .map(|(label, token)| (label.to_owned(), Secret::new(token)))
            .collect();
        Self { study: config.study_token.clone(), participants, admin: config.admin_token.clone(), book: None }
    }

    /// These tokens and those `book` issues.
    pub fn with_book(mut self, book: Option<std::sync::Arc<dyn ParticipantBook>>) -> Self {
        self.book = book;
        self
    }

    /// What `token` allows a hello naming `participant`.
    pub fn grant(&self, token: Option<&Secret>, participant: Option<&str>) -> Result<Grant, Denied> {
        let issued = match (token, &self.book) {
            (Some(token), Some(book)) => book.check(token),
            _ => TokenCheck::Unknown,
        };
        // With issued tokens about (a study), an offered token must be one: a voided link is
        // refused, not let in as if it were no token.
        let offered_to_book = token.is_some() && self.book.is_some();
        if self.study.is_none() && self.participants.is_empty() && !offered_to_book {
            return Ok(Grant::Any);
        }
        let token = token.ok_or(Denied::Missing)?;
        // Every configured token is compared (no early exit), each in constant time.
        let study = self.study.as_ref().is_some_and(|s| s.matches(token));
        let mut label = match &issued {
            TokenCheck::Valid(label) => Some(label),
            _ => None,
        };
        for (name, secret) in &self.participants {
            if secret.matches(token) {
                label = Some(name);
            }
        }
        match (study, label) {
            (true, _) => Ok(Grant::Any),
            (false, Some(label)) => match participant {
                Some(asked) if asked != label => {
                    Err(Denied::OtherParticipant { token_for: label.clone(), asked: asked.to_owned() })
                }
                _ => Ok(Grant::Participant(label.clone())),
            },
            (false, None) => match issued {
                TokenCheck::Void(why) => Err(Denied::Void(why)),
                _ if self.book.is_some() => Err(Denied::UnknownLink),
                _ => Err(Denied::Wrong),
            },
        }
    }

    /// Whether a request with this `Authorization` header value may see the admin surface: the
    /// admin token as a bearer token, or without an admin token a `local` request (from this
    /// machine, not forwarded by an unknown proxy).
    pub fn admin(&self, authorization: Option<&str>, local: bool) -> Result<(), AdminDenied> {
        let Some(admin) = &self.admin else {
            return if local { Ok(()) } else { Err(AdminDenied::NotLoopback) };
        };
        let offered = authorization.and_then(|v| v.strip_prefix("Bearer ")).map(str::trim);
        match offered {
            None => Err(AdminDenied::Missing),
            Some(offered) if admin.matches(&Secret::new(offered)) => Ok(()),
            Some(_) => Err(AdminDenied::Wrong),
        }
    }
}

/// Why the admin surface refused a request.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum AdminDenied {
    /// No admin token is configured and the request is not from this machine (or an unknown
    /// proxy forwarded it).
    NotLoopback,
    /// No `Authorization: Bearer` header.
    Missing,
    /// Not the admin token (counts as a failed attempt).
    Wrong,
}

impl AdminDenied {
    /// What the requester is told.
    pub fn message(&self) -> &'static str {
        match self {
            Self::NotLoopback => "the admin surface answers only this machine unless admin_token is set",
            Self::Missing => "the admin surface needs `Authorization: Bearer <admin_token>`",
            Self::Wrong => "the admin token is wrong",
        }
    }
}

/// Failed token attempts per address in the current window.
pub(crate) struct Failures {
    limit: usize,
    book: Mutex<HashMap<IpAddr, (Instant, usize)>>,
}

impl Failures {
    /// At most `limit` failures per address per [`FAILURE_WINDOW`].
    pub fn new(limit: usize) -> Self {
        Self { limit, book: Mutex::default() }
    }

    /// How long `ip` must still wait, if it spent its failures (at `now`).
    pub fn blocked(&self, ip: IpAddr, now: Instant) -> Option<Duration> {
        let book = lock(&self.book);
        let &(since, count) = book.get(&ip)?;
        let left = FAILURE_WINDOW.checked_sub(now.saturating_duration_since(since))?;
        (count >= self.limit && !left.is_zero()).then_some(left)
    }

    /// Counts a failure of `ip` (at `now`); old windows are forgotten.
    pub fn failed(&self, ip: IpAddr, now: Instant) {
        let mut book = lock(&self.book);
        book.retain(|_, (since, _)| now.saturating_duration_since(*since) < FAILURE_WINDOW);
        let entry = book.entry(ip).or_insert((now, 0));
        entry.1 += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tokens(study: Option<&str>, participants: &[&str], admin: Option<&str>) -> Tokens {
        Tokens::new(&Config {
            study_token: study.map(Secret::new),
            participant_tokens: participants.iter().map(|p| Secret::new(*p)).collect(),
            admin_token: admin.map(Secret::new),
            ..Config::default()
        })
    }

    #[test]
    fn a_participant_token_opens_only_its_participants_sessions() {
        let t = tokens(Some("study-token"), &["P01:token-of-p01", "P02:token-of-p02"], None);
        let p01 = Secret::new("token-of-p01");
        assert_eq!(t.grant(Some(&p01), Some("P01")), Ok(Grant::Participant("P01".into())));
        assert_eq!(t.grant(Some(&p01), None), Ok(Grant::Participant("P01".into())), "the label follows the token");
        let other = t.grant(Some(&p01), Some("P02")).unwrap_err();
        assert!(other.message().contains("`P01`") && other.message().contains("`P02`"), "{}", other.message());
        assert_eq!(t.grant(Some(&Secret::new("study-token")), Some("P02")), Ok(Grant::Any));
        assert_eq!(t.grant(Some(&Secret::new("token-of-p0")), Some("P01")), Err(Denied::Wrong));
        assert_eq!(t.grant(None, Some("P01")), Err(Denied::Missing));
        assert_eq!(tokens(None, &[], None).grant(None, None), Ok(Grant::Any), "no tokens: loopback only");
    }

    struct Issued;
    impl ParticipantBook for Issued {
        fn check(&self, token: &Secret) -> TokenCheck {
            if Secret::new("issued-to-p07").matches(token) {
                TokenCheck::Valid("P07".to_owned())
            } else if Secret::new("voided-of-p07").matches(token) {
                TokenCheck::Void("the study has ended".to_owned())
            } else {
                TokenCheck::Unknown
            }
        }
    }

    #[test]
    fn tokens_issued_at_run_time_open_their_participants_sessions_and_no_others() {
        let t = tokens(None, &[], None).with_book(Some(std::sync::Arc::new(Issued)));
        let issued = Secret::new("issued-to-p07");
        assert_eq!(t.grant(Some(&issued), None), Ok(Grant::Participant("P07".into())));
        assert!(matches!(t.grant(Some(&issued), Some("P08")), Err(Denied::OtherParticipant { .. })));
        let guess = t.grant(Some(&Secret::new("guessed")), Some("P07")).unwrap_err();
        assert_eq!(guess, Denied::UnknownLink, "an unknown link is refused");
        assert!(guess.counts_as_failure() && guess.message().contains("new link"), "{}", guess.message());
        let void = t.grant(Some(&Secret::new("voided-of-p07")), Some("P07")).unwrap_err();
        assert_eq!(void, Denied::Void("the study has ended".into()), "a voided link is refused, as void");
        assert!(!void.counts_as_failure(), "a void link is no guess");
        assert!(
            void.message().contains("the study has ended") && void.message().contains("new link"),
            "{}",
            void.message()
        );
        assert_eq!(t.grant(None, Some("P07")), Ok(Grant::Any), "without tokens configured, no token is loopback's");
        let guarded = tokens(Some("study-token"), &[], None).with_book(Some(std::sync::Arc::new(Issued)));
        assert_eq!(guarded.grant(Some(&issued), Some("P07")), Ok(Grant::Participant("P07".into())));
        assert_eq!(guarded.grant(None, Some("P07")), Err(Denied::Missing));
    }

    #[test]
    fn the_admin_surface_wants_its_token_or_a_local_request() {
        let (remote, local) = (false, true);
        let open = tokens(Some("study-token"), &[], None);
        assert_eq!(open.admin(None, local), Ok(()));
        assert_eq!(open.admin(None, remote), Err(AdminDenied::NotLoopback));
        let guarded = tokens(Some("study-token"), &[], Some("admin-token"));
        assert_eq!(guarded.admin(Some("Bearer admin-token"), remote), Ok(()));
        assert_eq!(guarded.admin(None, local), Err(AdminDenied::Missing), "with a token, loopback needs it too");
        assert_eq!(guarded.admin(Some("Bearer study-token"), remote), Err(AdminDenied::Wrong));
        assert_eq!(guarded.admin(Some("admin-token"), remote), Err(AdminDenied::Missing), "only as a bearer");
    }

    #[test]
    fn an_address_is_blocked_after_its_failures_until_the_window_ends() {
        let failures = Failures::new(3);
        let (ip, other): (IpAddr, IpAddr) = ([10, 0, 0, 1].into(), [10, 0, 0, 2].into());
        let start = Instant::now();
        for i in 0..3 {
            assert_eq!(failures.blocked(ip, start), None, "after {i} failures");
            failures.failed(ip, start + Duration::from_secs(i));
        }
        let left = failures.blocked(ip, start + Duration::from_secs(10)).expect("blocked after 3");
        assert_eq!(left, Duration::from_secs(50));
        assert_eq!(failures.blocked(other, start), None, "other addresses are not affected");
        assert_eq!(failures.blocked(ip, start + FAILURE_WINDOW), None, "a new window starts");
        failures.failed(ip, start + FAILURE_WINDOW);
        assert_eq!(failures.blocked(ip, start + FAILURE_WINDOW), None, "one failure in the new window");
    }
}
