//! Infraction counting as CARLA's CoRL2017 benchmark does it: an infraction is counted when the
//! off-road (or opposite-lane) fraction has risen by more than its threshold over the last 10
//! frames; the next 20 frames are then skipped, so one excursion is not counted many times.

/// Threshold of the off-road fraction.
pub const OFFROAD_THRESHOLD: f32 = 0.3;
/// Threshold of the opposite-lane fraction.
pub const OTHERLANE_THRESHOLD: f32 = 0.4;
pub const FRAMES_SKIP: usize = 10;
pub const FRAMES_RECOUNT: usize = 20;

/// Counts infractions in a per-frame trace of a footprint fraction.
pub fn count_infractions(trace: &[f32], threshold: f32) -> usize {
    let mut count = 0;
    let mut i = FRAMES_SKIP;
    while i < trace.len() {
        if trace[i] - trace[i - FRAMES_SKIP] > threshold {
            count += 1;
            i += FRAMES_RECOUNT;
        }
        i += 1;
    }
    count
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_excursion_counts_once_and_two_count_twice() {
        let mut trace = vec![0.0; 100];
        assert_eq!(count_infractions(&trace, OFFROAD_THRESHOLD), 0);
        for v in &mut trace[30..45] {
            *v = 0.8;
        }
        assert_eq!(count_infractions(&trace, OFFROAD_THRESHOLD), 1);
        for v in &mut trace[80..100] {
            *v = 0.8;
        }
        assert_eq!(count_infractions(&trace, OFFROAD_THRESHOLD), 2);
    }

    #[test]
    fn slow_drift_and_small_rises_do_not_count() {
        // Rising 0.02 a frame: 0.2 over 10 frames, below 0.3.
        let drift: Vec<f32> = (0..60).map(|i| (i as f32 * 0.02).min(1.0)).collect();
        assert_eq!(count_infractions(&drift, OFFROAD_THRESHOLD), 0);
        let step: Vec<f32> = (0..40).map(|i| if i >= 20 { 0.35 } else { 0.0 }).collect();
        assert_eq!(count_infractions(&step, OFFROAD_THRESHOLD), 1);
        assert_eq!(count_infractions(&step, OTHERLANE_THRESHOLD), 0);
    }

    #[test]
    fn a_sustained_excursion_counts_once_and_rises_after_the_skip_count_again() {
        let sustained: Vec<f32> = (0..60).map(|i| if i >= 10 { 1.0 } else { 0.0 }).collect();
        assert_eq!(count_infractions(&sustained, OFFROAD_THRESHOLD), 1);
        // Ten frames out, ten frames back, three times: each rise lies past the previous skip.
        let square: Vec<f32> = (0..60).map(|i| ((i / 10) % 2) as f32).collect();
        assert_eq!(count_infractions(&square, OFFROAD_THRESHOLD), 3);
    }
}
