//! Where each finger is between its touch events. A page gets touch events when it gets to them:
//! at 60 Hz on a quick tablet, at 4–15 Hz on a slow or busy one, so a stance finger's position
//! read at input time would stand still between events and jump at each one, and the server
//! would see a foot that stops and slides by turns (stop-and-go). [`FingerTracks`] keeps each
//! finger's last two samples with their event times, and answers for any time: between them the
//! straight line, after the last one the same slide carried on for up to one event interval;
//! with no event by then the finger has stopped where it was last seen.
//!
//! A finger seen only once has no slide yet: [`FingerTracks::known_until_ms`] tells the page to
//! wait for its next event before sending the inputs after its landing, so a landing on a slow
//! page is not a foot that stands, then jumps a whole event interval.
//!
//! Two events further apart than the page's events usually are ([`FingerTracks::slide_limit_ms`]:
//! [`MAX_CARRY_MS`] on a quick page, up to [`MAX_SLIDE_SPAN_MS`] on one whose recent events came
//! that slowly) are no slide to carry on (a finger that rested, then jumped), so the finger stays
//! at the later one.

use glam::Vec2;

/// Two events of a finger this far apart (ms) are a slide to carry on whatever the page's rate.
pub const MAX_CARRY_MS: f64 = 150.0;
/// The longest span (ms) that is a slide, on a page whose events come that slowly.
pub const MAX_SLIDE_SPAN_MS: f64 = 300.0;
/// A span is a slide up to this many times the page's usual event interval.
const SLIDE_SPAN_FACTOR: f64 = 2.0;
/// The page's usual event interval is the median of this many recent slides (of any finger).
const RECENT_SPANS: usize = 9;
/// Fewer recent slides than this say nothing about the page's rate.
const MIN_RECENT_SPANS: usize = 3;
/// A finger's slide is carried on for this many of its event intervals at most: to where the next
/// event is due, not beyond (a lift between two events is not seen until the second).
const CARRY_INTERVALS: f64 = 1.0;
/// Events closer together than this (ms) replace the last sample instead of starting a new one,
/// so the slide is never worked out over a sliver of time.
const MIN_SPAN_MS: f64 = 4.0;

#[derive(Clone, Copy, Debug, PartialEq)]
struct Sample {
    region_pos: Vec2,
    time_ms: f64,
}

/// One finger's recent samples.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Track {
    id: u32,
    before: Option<Sample>,
    last: Sample,
    /// Whether `before` to `last` is a slide (else the finger rested, then jumped).
    slides: bool,
}

impl Track {
    fn at(&self, time_ms: f64) -> Vec2 {
        let Some(before) = self.before else {
            return self.last.region_pos;
        };
        let span_ms = self.last.time_ms - before.time_ms;
        if span_ms <= 0.0 || time_ms <= before.time_ms {
            return if time_ms <= before.time_ms { before.region_pos } else { self.last.region_pos };
        }
        if time_ms > self.last.time_ms && (!self.slides || time_ms > self.last.time_ms + CARRY_INTERVALS * span_ms) {
            // No slide, or no event where the next was due: the finger is where it was last seen.
            return self.last.region_pos;
        }
        let per_ms = (self.last.region_pos - before.region_pos) / span_ms as f32;
        before.region_pos + per_ms * (time_ms - before.time_ms) as f32
    }
}

/// Every finger down, by touch id (see the module documentation).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FingerTracks {
    tracks: Vec<Track>,
    /// The spans (ms) of the latest slides of any finger, newest last.
    recent_spans_ms: Vec<f64>,
}

impl FingerTracks {
    /// A finger lands (or, if known, moves) at `region_pos` at `time_ms`.
    pub fn down(&mut self, id: u32, region_pos: Vec2, time_ms: f64) {
        if self.tracks.iter().any(|t| t.id == id) {
            self.moved(id, region_pos, time_ms);
            return;
        }
        self.tracks.push(Track { id, before: None, last: Sample { region_pos, time_ms }, slides: false });
    }

    /// A finger moves; an event older than the finger's last one is dropped.
    pub fn moved(&mut self, id: u32, region_pos: Vec2, time_ms: f64) {
        let limit_ms = self.slide_limit_ms();
        let Some(track) = self.tracks.iter_mut().find(|t| t.id == id) else {
            return;
        };
        let sample = Sample { region_pos, time_ms };
        if !time_ms.is_finite() || time_ms < track.last.time_ms {
            return;
        }
        if time_ms - track.last.time_ms < MIN_SPAN_MS && track.before.is_some() {
            track.last = sample;
            return;
        }
        let span_ms = time_ms - track.last.time_ms;
        let moved = region_pos != track.last.region_pos;
        track.before = Some(track.last);
        track.last = sample;
        track.slides = span_ms <= limit_ms;
        if moved && (MIN_SPAN_MS..=MAX_SLIDE_SPAN_MS).contains(&span_ms) {
            if self.recent_spans_ms.len() == RECENT_SPANS {
                self.recent_spans_ms.remove(0);
            }
            self.recent_spans_ms.push(span_ms);
        }
    }

    /// The longest span between two events of a finger that is a slide (ms): [`MAX_CARRY_MS`], or
    /// on a page whose recent slides came further apart [`SLIDE_SPAN_FACTOR`] times their median
    /// interval, [`MAX_SLIDE_SPAN_MS`] at most.
    pub fn slide_limit_ms(&self) -> f64 {
        if self.recent_spans_ms.len() < MIN_RECENT_SPANS {
            return MAX_CARRY_MS;
        }
        let mut spans = self.recent_spans_ms.clone();
        spans.sort_by(f64::total_cmp);
        (SLIDE_SPAN_FACTOR * spans[spans.len() / 2]).clamp(MAX_CARRY_MS, MAX_SLIDE_SPAN_MS)
    }

    /// The latest time (ms, at most `now_ms`) for which every finger's position is known: a
    /// finger seen only once may be sliding at a speed its next event tells, so the inputs after
    /// its landing wait for that event, or (a finger that landed and rests) until the longest a
    /// slide's events may lie apart has passed.
    pub fn known_until_ms(&self, now_ms: f64) -> f64 {
        let limit_ms = self.slide_limit_ms();
        self.tracks
            .iter()
            .filter(|t| t.before.is_none() && now_ms - t.last.time_ms < limit_ms)
            .map(|t| t.last.time_ms)
            .fold(now_ms, f64::min)
    }

    /// A finger lifts.
    pub fn up(&mut self, id: u32) {
        self.tracks.retain(|t| t.id != id);
    }

    /// Every finger lifts.
    pub fn clear(&mut self) {
        self.tracks.clear();
    }

    /// Where finger `id` is at `time_ms` (region coordinates), if it is down.
    pub fn at(&self, id: u32, time_ms: f64) -> Option<Vec2> {
        self.tracks.iter().find(|t| t.id == id).map(|t| t.at(time_ms))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Vec2, b: Vec2) -> bool {
        (a - b).length() < 1e-5
    }

    #[test]
    fn a_finger_sampled_at_8_hz_is_where_its_slide_puts_it_in_between() {
        let mut tracks = FingerTracks::default();
        // Sliding down the region at 0.5 per second, events 125 ms apart.
        let pos = |t: f64| Vec2::new(0.4, 0.7 - 0.5 * (t / 1000.0) as f32);
        tracks.down(1, pos(0.0), 0.0);
        assert!(close(tracks.at(1, 60.0).unwrap(), pos(0.0)), "one sample: it stays");
        tracks.moved(1, pos(125.0), 125.0);
        for t in [125.0, 150.0, 200.0, 250.0] {
            assert!(close(tracks.at(1, t).unwrap(), pos(t)), "{t} ms: {}", tracks.at(1, t).unwrap());
        }
        assert!(close(tracks.at(1, 60.0).unwrap(), pos(60.0)), "between the samples: the line");
        assert!(close(tracks.at(1, 1000.0).unwrap(), pos(125.0)), "no event since: where it was last seen");
        tracks.up(1);
        assert_eq!(tracks.at(1, 300.0), None);
    }

    #[test]
    fn a_quick_page_carries_a_slide_on_only_a_little_and_a_still_finger_stays() {
        let mut tracks = FingerTracks::default();
        tracks.down(2, Vec2::new(0.5, 0.5), 0.0);
        tracks.moved(2, Vec2::new(0.5, 0.49), 16.0);
        let carried = tracks.at(2, 30.0).unwrap();
        assert!(
            (carried.y - (0.5 - 0.01 * 30.0 / 16.0)).abs() < 1e-5,
            "carried on to the next event's time: {carried}"
        );
        assert!(close(tracks.at(2, 500.0).unwrap(), Vec2::new(0.5, 0.49)), "no event since: it stopped there");
        tracks.moved(2, Vec2::new(0.5, 0.49), 32.0);
        assert!(close(tracks.at(2, 500.0).unwrap(), Vec2::new(0.5, 0.49)), "not moving: it stays");
        // Events a millisecond apart do not make a slide of their own.
        tracks.moved(2, Vec2::new(0.5, 0.485), 33.0);
        assert!(tracks.at(2, 40.0).unwrap().y < 0.485);
        tracks.moved(2, Vec2::new(0.9, 0.9), 20.0);
        assert!(tracks.at(2, 33.0).unwrap().y < 0.5, "an older event is dropped");
    }

    /// A finger sliding down the region at 0.5 per second, sampled every `interval_ms` from
    /// `from_ms` for `events` events; returns where it is at a time.
    fn slide(tracks: &mut FingerTracks, id: u32, from_ms: f64, interval_ms: f64, events: u32) -> fn(f64) -> Vec2 {
        fn pos(t: f64) -> Vec2 {
            Vec2::new(0.4, 0.9 - 0.5 * (t / 1000.0) as f32)
        }
        tracks.down(id, pos(from_ms), from_ms);
        for i in 1..events {
            let t = from_ms + f64::from(i) * interval_ms;
            tracks.moved(id, pos(t), t);
        }
        pos
    }

    #[test]
    fn on_a_page_whose_events_come_250_ms_apart_a_slide_is_carried_on_to_the_next_event() {
        let mut tracks = FingerTracks::default();
        // Three slides 250 ms apart tell the page's rate; each later one is carried on.
        let pos = slide(&mut tracks, 1, 0.0, 250.0, 4);
        assert!((tracks.slide_limit_ms() - MAX_SLIDE_SPAN_MS).abs() < 1e-9, "{}", tracks.slide_limit_ms());
        tracks.moved(1, pos(1000.0), 1000.0);
        for t in [1100.0, 1200.0, 1250.0] {
            assert!(close(tracks.at(1, t).unwrap(), pos(t)), "{t} ms: {} (not {})", tracks.at(1, t).unwrap(), pos(t));
        }
        assert!(close(tracks.at(1, 1400.0).unwrap(), pos(1000.0)), "no event where the next was due: it stopped");
        // A finger that lands on the same page is carried on from its first slide.
        tracks.down(2, pos(1100.0), 1100.0);
        tracks.moved(2, pos(1350.0), 1350.0);
        assert!(close(tracks.at(2, 1500.0).unwrap(), pos(1500.0)), "{}", tracks.at(2, 1500.0).unwrap());
    }

    #[test]
    fn a_rest_is_no_slide_on_a_quick_page_nor_on_a_slow_one() {
        // A quick page: slides 16 ms apart, then the finger rests 570 ms and jumps.
        let mut tracks = FingerTracks::default();
        let pos = slide(&mut tracks, 1, 0.0, 16.0, 10);
        assert_eq!(tracks.slide_limit_ms(), MAX_CARRY_MS);
        tracks.moved(1, pos(144.0) - Vec2::new(0.0, 0.1), 714.0);
        assert!(
            close(tracks.at(1, 800.0).unwrap(), pos(144.0) - Vec2::new(0.0, 0.1)),
            "{}",
            tracks.at(1, 800.0).unwrap()
        );
        // A slow page (slides 200 ms apart): a span of 400 ms is past what is carried on, too.
        let mut tracks = FingerTracks::default();
        let pos = slide(&mut tracks, 1, 0.0, 200.0, 5);
        assert!((tracks.slide_limit_ms() - MAX_SLIDE_SPAN_MS).abs() < 1e-9);
        tracks.moved(1, pos(800.0) - Vec2::new(0.0, 0.1), 1200.0);
        assert!(
            close(tracks.at(1, 1300.0).unwrap(), pos(800.0) - Vec2::new(0.0, 0.1)),
            "{}",
            tracks.at(1, 1300.0).unwrap()
        );
        // Slides 100 ms apart: a 250 ms span is a rest (more than twice the page's interval).
        let mut tracks = FingerTracks::default();
        let pos = slide(&mut tracks, 1, 0.0, 100.0, 5);
        assert!((tracks.slide_limit_ms() - 200.0).abs() < 1e-9, "{}", tracks.slide_limit_ms());
        tracks.moved(1, pos(400.0) - Vec2::new(0.0, 0.1), 650.0);
        assert!(close(tracks.at(1, 700.0).unwrap(), pos(400.0) - Vec2::new(0.0, 0.1)));
    }

    #[test]
    fn the_inputs_after_a_landing_wait_for_the_fingers_next_event_or_for_its_rest() {
        let mut tracks = FingerTracks::default();
        assert_eq!(tracks.known_until_ms(100.0), 100.0, "no finger: everything is known");
        let pos = slide(&mut tracks, 1, 0.0, 125.0, 4);
        assert_eq!(tracks.known_until_ms(400.0), 400.0, "a sliding finger is carried on");
        // A second finger lands at 450 ms: until its next event the inputs stop at its landing.
        tracks.down(2, pos(450.0), 450.0);
        assert_eq!(tracks.known_until_ms(500.0), 450.0);
        tracks.moved(2, pos(575.0), 575.0);
        assert_eq!(tracks.known_until_ms(580.0), 580.0);
        assert!(close(tracks.at(2, 500.0).unwrap(), pos(500.0)), "and the wait lies on its slide");
        // A finger that lands and rests holds them back no longer than a slide's events lie apart.
        tracks.down(3, Vec2::new(0.6, 0.5), 600.0);
        let limit_ms = tracks.slide_limit_ms();
        assert!((limit_ms - 250.0).abs() < 1e-9, "twice the page's 125 ms: {limit_ms}");
        assert_eq!(tracks.known_until_ms(600.0 + limit_ms - 1.0), 600.0);
        assert_eq!(tracks.known_until_ms(600.0 + limit_ms), 600.0 + limit_ms);
    }

    #[test]
    fn a_finger_that_rested_and_then_jumped_is_not_carried_past_where_it_landed() {
        let mut tracks = FingerTracks::default();
        tracks.down(1, Vec2::new(0.4, 0.6), 0.0);
        tracks.moved(1, Vec2::new(0.4, 0.5), 570.0);
        assert!(close(tracks.at(1, 650.0).unwrap(), Vec2::new(0.4, 0.5)), "{}", tracks.at(1, 650.0).unwrap());
        assert!((tracks.at(1, 285.0).unwrap().y - 0.55).abs() < 1e-5, "between the two: still the line");
    }
}
