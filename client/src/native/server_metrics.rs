//! Reading the server's `GET /metrics` (Prometheus text) for the figures a load run reports
//! beside its own: realtime tick durations and skipped ticks. A plain HTTP/1.1 GET over TCP.

use std::time::Duration;

use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// The counters of one scrape.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Scrape {
    /// `(upper bound in seconds, cumulative count)` of the tick-duration histogram, `+Inf` last.
    pub tick_buckets: Vec<(f64, u64)>,
    /// Realtime ticks skipped because a tick ran late.
    pub ticks_skipped: u64,
    /// Poses replaced before a slow client read them.
    pub dropped_poses: u64,
}

/// What the server did between two scrapes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ServerFigures {
    /// Realtime ticks run.
    pub ticks: u64,
    /// The 99th percentile tick duration is at most this (the histogram bucket's bound, ms);
    /// `None` if beyond the largest finite bucket.
    pub tick_p99_ms_at_most: Option<f64>,
    /// The median likewise.
    pub tick_p50_ms_at_most: Option<f64>,
    /// Ticks skipped because one ran late.
    pub ticks_skipped: u64,
    /// Poses the server replaced before a client read them.
    pub dropped_poses: u64,
}

/// `http://host:port/metrics` for a `ws://host:port/...` session URL.
pub fn metrics_address(ws_url: &str) -> Option<String> {
    let rest = ws_url.strip_prefix("ws://")?;
    let authority = rest.split('/').next()?;
    (!authority.is_empty()).then(|| authority.to_owned())
}

/// Scrapes the `/metrics` of the server behind the session URL `ws_url`; `None` if it has no
/// `ws://` address or does not answer.
pub async fn scrape_for(ws_url: &str) -> Option<Scrape> {
    scrape(&metrics_address(ws_url)?).await.ok()
}

/// Scrapes `GET /metrics` from `authority` (`host:port`).
pub async fn scrape(authority: &str) -> Result<Scrape, String> {
    let fetch = async {
        let mut stream = TcpStream::connect(authority).await.map_err(|e| format!("connect {authority}: {e}"))?;
        let request = format!("GET /metrics HTTP/1.1\r\nHost: {authority}\r\nConnection: close\r\n\r\n");
        stream.write_all(request.as_bytes()).await.map_err(|e| e.to_string())?;
        let mut body = String::new();
        stream.read_to_string(&mut body).await.map_err(|e| e.to_string())?;
        Ok::<_, String>(body)
    };
    let text = tokio::time::timeout(Duration::from_secs(5), fetch)
        .await
        .map_err(|_| format!("GET http://{authority}/metrics timed out"))??;
    if !text.starts_with("HTTP/1.1 200") {
        return Err(format!("GET http://{authority}/metrics: {}", text.lines().next().unwrap_or("no answer")));
    }
    Ok(parse(&text))
}

/// The counters in a Prometheus text body (other lines are ignored).
pub fn parse(text: &str) -> Scrape {
    let mut scrape = Scrape::default();
    for line in text.lines() {
        let Some((name, value)) = line.rsplit_once(' ') else { continue };
        let Ok(value) = value.parse::<f64>() else { continue };
        if let Some(bound) = name.strip_prefix("touchwalker_tick_duration_seconds_bucket{le=\"") {
            let bound = bound.trim_end_matches("\"}");
            let bound = if bound == "+Inf" { f64::INFINITY } else { bound.parse().unwrap_or(f64::NAN) };
            scrape.tick_buckets.push((bound, value as u64));
        } else if name == "touchwalker_ticks_skipped_total" {
            scrape.ticks_skipped = value as u64;
        } else if name == "touchwalker_dropped_poses_total" {
            scrape.dropped_poses = value as u64;
        }
    }
    scrape
}

impl ServerFigures {
    /// What happened between `before` and `after`.
    pub fn between(before: &Scrape, after: &Scrape) -> Self {
        let deltas: Vec<(f64, u64)> = after
            .tick_buckets
            .iter()
            .map(|&(bound, count)| {
                let earlier = before.tick_buckets.iter().find(|b| b.0 == bound).map_or(0, |b| b.1);
                (bound, count.saturating_sub(earlier))
            })
            .collect();
        let ticks = deltas.last().map_or(0, |d| d.1);
        let quantile = |q: f64| {
            let needed = (q * ticks as f64).ceil() as u64;
            deltas.iter().find(|d| d.1 >= needed && ticks > 0).map(|d| d.0 * 1e3).filter(|ms| ms.is_finite())
        };
        Self {
            ticks,
            tick_p99_ms_at_most: quantile(0.99),
            tick_p50_ms_at_most: quantile(0.5),
            ticks_skipped: after.ticks_skipped.saturating_sub(before.ticks_skipped),
            dropped_poses: after.dropped_poses.saturating_sub(before.dropped_poses),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const BEFORE: &str = "touchwalker_tick_duration_seconds_bucket{le=\"0.001\"} 10\n\
        touchwalker_tick_duration_seconds_bucket{le=\"0.01\"} 10\n\
        touchwalker_tick_duration_seconds_bucket{le=\"+Inf\"} 10\n\
        touchwalker_ticks_skipped_total 1\n";
    const AFTER: &str = "# HELP x\n\
        touchwalker_tick_duration_seconds_bucket{le=\"0.001\"} 100\n\
        touchwalker_tick_duration_seconds_bucket{le=\"0.01\"} 109\n\
        touchwalker_tick_duration_seconds_bucket{le=\"+Inf\"} 110\n\
        touchwalker_ticks_skipped_total 3\n";

    #[test]
    fn figures_are_the_difference_between_scrapes() {
        let figures = ServerFigures::between(&parse(BEFORE), &parse(AFTER));
        assert_eq!((figures.ticks, figures.ticks_skipped), (100, 2));
        assert_eq!(figures.tick_p50_ms_at_most, Some(1.0));
        // 99 of 100 ticks within 10 ms, the last beyond every finite bucket.
        assert_eq!(figures.tick_p99_ms_at_most, Some(10.0));
        assert_eq!(metrics_address("ws://127.0.0.1:8620/ws").as_deref(), Some("127.0.0.1:8620"));
        assert_eq!(metrics_address("http://x"), None);
    }
}
