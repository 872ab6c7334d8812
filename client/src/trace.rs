//! Recorded touch traces: the format is the motion core's ([`touchwalker_motion::touch_trace`],
//! re-exported here); this module checks that the client's synthesized gaits survive it.

pub use touchwalker_motion::touch_trace::*;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gait::{Gait, GaitSynth};
    use crate::ui::TouchRegion;

    #[test]
    fn a_synthesized_gait_round_trips() {
        let region = TouchRegion::scaled(1.25);
        let synth = GaitSynth::new(Gait::Mixed, region);
        let trace = TouchTrace { header: Some(TraceHeader::for_region(&region)), frames: synth.frames(30.0, 12.0) };
        let text = trace.to_jsonl();
        assert_eq!(text.lines().count(), 1 + trace.frames.len());
        let back = TouchTrace::parse(&text).unwrap();
        assert_eq!(back.header, trace.header);
        assert_eq!(back.frames.len(), trace.frames.len());
        for (a, b) in back.frames.iter().zip(&trace.frames) {
            assert!((a.time_secs - b.time_secs).abs() < 1e-6, "{} came back as {}", b.time_secs, a.time_secs);
            assert!((a.joystick - b.joystick).length() < 1e-6);
            assert_eq!(a.touches.len(), b.touches.len(), "at {} s", b.time_secs);
            for (x, y) in a.touches.iter().zip(&b.touches) {
                assert!(x.0 == y.0 && (x.1 - y.1).length() < 1e-6, "at {} s: {x:?} came back from {y:?}", b.time_secs);
            }
        }
        assert_eq!(back.region(), region);
    }
}
