//! The server's one error type for HTTP answers: a status and a message that says what was wrong,
//! sent as a plain-text body (with `Retry-After` when the client should wait). The admin surface,
//! the study's API and the study itself refuse through it.

use std::fmt;

use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

/// A refused HTTP request: its status and why.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct HttpError {
    /// 400, 401, 404, 409, 429, 500...
    pub status: StatusCode,
    /// Why, for the person reading the body.
    pub message: String,
    /// Seconds the client should wait before trying again (429).
    pub retry_after_s: Option<u64>,
}

impl HttpError {
    /// A refusal with `status` and `message`.
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        Self { status, message: message.into(), retry_after_s: None }
    }

    /// The same, asking the client to wait `seconds` (`Retry-After`).
    pub fn retry_after(self, seconds: u64) -> Self {
        Self { retry_after_s: Some(seconds), ..self }
    }
}

impl fmt::Display for HttpError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.status, self.message)
    }
}

impl std::error::Error for HttpError {}

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let mut body = self.message;
        if !body.ends_with('\n') {
            body.push('\n');
        }
        let mut response = (self.status, [(header::CONTENT_TYPE, "text/plain; charset=utf-8")], body).into_response();
        if let Some(seconds) = self.retry_after_s {
            response.headers_mut().insert(header::RETRY_AFTER, seconds.into());
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_refusal_is_its_status_and_its_message_as_text() {
        let response = HttpError::new(StatusCode::TOO_MANY_REQUESTS, "wait").retry_after(3).into_response();
        assert_eq!(response.status(), StatusCode::TOO_MANY_REQUESTS);
        assert_eq!(response.headers()[header::RETRY_AFTER], "3");
        assert_eq!(response.headers()[header::CONTENT_TYPE], "text/plain; charset=utf-8");
        let body = axum::body::to_bytes(response.into_body(), 1024).await.unwrap();
        assert_eq!(&body[..], b"wait\n");
    }
}
