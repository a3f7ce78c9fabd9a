//! Turns a recorded planar path into VLN-CE's discrete actions (forward a fixed distance, turn a
//! fixed angle, STOP), and says how far the discrete path strays from the recorded one.
//!
//! The agent starts at the first recorded pose, facing the robot's heading. Poses are visited in
//! time order; at each, the agent turns while the robot's heading is at least `TURN_TRIGGER` of a
//! turn step away from its own, then steps forward while the robot is at least half a step ahead
//! along the agent's heading. Turns trigger past the half-way point so that heading noise about
//! that point does not make the agent turn left and right in turn; there is no backward action,
//! so forward steps round to the nearest. Turns come first, so an arc becomes turn-then-move.

use std::f64::consts::PI;

use super::cdr::Pose2;
use crate::episode::{MOVE_FORWARD, STOP, TURN_LEFT, TURN_RIGHT};

/// A turn is taken once the heading error reaches this fraction of a turn step.
const TURN_TRIGGER: f64 = 0.6;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepSizes {
    /// Metres per MOVE_FORWARD.
    pub forward: f64,
    /// Radians per TURN_LEFT / TURN_RIGHT.
    pub turn: f64,
}

/// The discrete episode over a recorded path.
#[derive(Debug, Clone, PartialEq)]
pub struct Discrete {
    /// One per state, the last is STOP.
    pub actions: Vec<u8>,
    /// For each state (before its action), the time at which the recorded pose was nearest it.
    pub state_times: Vec<i64>,
    /// The agent's position in each state.
    pub positions: Vec<(f64, f64)>,
    /// Distance from each recorded position to the discrete path: the largest and the mean.
    pub deviation_max: f64,
    pub deviation_mean: f64,
}

fn wrap(angle: f64) -> f64 {
    let a = (angle + PI).rem_euclid(2.0 * PI) - PI;
    if a == -PI {
        PI
    } else {
        a
    }
}

#[derive(Clone, Copy)]
struct State {
    x: f64,
    y: f64,
    heading: f64,
}

/// `poses` are in time order and not empty.
pub fn discretise(poses: &[(i64, Pose2)], sizes: StepSizes) -> Discrete {
    let (_, first) = poses[0];
    let mut agent = State { x: first.x, y: first.y, heading: first.yaw };
    let mut states = vec![agent];
    let mut actions = Vec::new();
    // The pose index at which each action was taken: state k spans poses [taken[k-1], taken[k]].
    let mut taken = Vec::new();
    for (i, (_, pose)) in poses.iter().enumerate() {
        loop {
            let error = wrap(pose.yaw - agent.heading);
            let along = (pose.x - agent.x) * agent.heading.cos() + (pose.y - agent.y) * agent.heading.sin();
            let action = if error >= TURN_TRIGGER * sizes.turn {
                agent.heading = wrap(agent.heading + sizes.turn);
                TURN_LEFT
            } else if error <= -TURN_TRIGGER * sizes.turn {
                agent.heading = wrap(agent.heading - sizes.turn);
                TURN_RIGHT
            } else if along >= 0.5 * sizes.forward {
                agent.x += sizes.forward * agent.heading.cos();
                agent.y += sizes.forward * agent.heading.sin();
                MOVE_FORWARD
            } else {
                break;
            };
            actions.push(action);
            taken.push(i);
            states.push(agent);
        }
    }
    actions.push(STOP);

    // Each state's time: the pose within its span nearest the state, a turn step counting as
    // much as a forward step.
    let per_radian = sizes.forward / sizes.turn;
    let state_times = states
        .iter()
        .enumerate()
        .map(|(k, state)| {
            let from = if k == 0 { 0 } else { taken[k - 1] };
            let to = if k < taken.len() { taken[k] } else { poses.len() - 1 };
            let distance = |pose: &Pose2| {
                (pose.x - state.x).hypot(pose.y - state.y) + wrap(pose.yaw - state.heading).abs() * per_radian
            };
            #[allow(clippy::expect_used)] // from <= to: every span between taken states holds a pose
            let best = (from..=to)
                .min_by(|&a, &b| distance(&poses[a].1).total_cmp(&distance(&poses[b].1)))
                .expect("a span holds at least one pose");
            poses[best].0
        })
        .collect();

    let positions: Vec<(f64, f64)> = states.iter().map(|s| (s.x, s.y)).collect();
    let deviations: Vec<f64> = poses.iter().map(|(_, p)| distance_to_path(&positions, p.x, p.y)).collect();
    Discrete {
        actions,
        state_times,
        deviation_max: deviations.iter().copied().fold(0.0, f64::max),
        deviation_mean: deviations.iter().sum::<f64>() / deviations.len() as f64,
        positions,
    }
}

/// Distance from a point to a polyline (a single point when it has one vertex).
fn distance_to_path(path: &[(f64, f64)], x: f64, y: f64) -> f64 {
    if path.len() == 1 {
        return (x - path[0].0).hypot(y - path[0].1);
    }
    path.windows(2)
        .map(|w| {
            let ((ax, ay), (bx, by)) = (w[0], w[1]);
            let (dx, dy) = (bx - ax, by - ay);
            let length2 = dx * dx + dy * dy;
            let t = if length2 > 0.0 { (((x - ax) * dx + (y - ay) * dy) / length2).clamp(0.0, 1.0) } else { 0.0 };
            (x - ax - t * dx).hypot(y - ay - t * dy)
        })
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    const SIZES: StepSizes = StepSizes { forward: 0.25, turn: 15.0 * PI / 180.0 };

    fn path(points: &[(f64, f64, f64)]) -> Vec<(i64, Pose2)> {
        points.iter().enumerate().map(|(i, &(x, y, yaw))| (i as i64 * 100, Pose2 { x, y, yaw })).collect()
    }

    #[test]
    fn a_straight_metre_is_four_forward_steps_then_stop() {
        let poses = path(&(0..=20).map(|i| (i as f64 * 0.05, 0.0, 0.0)).collect::<Vec<_>>());
        let d = discretise(&poses, SIZES);
        assert_eq!(d.actions, vec![MOVE_FORWARD; 4].into_iter().chain([STOP]).collect::<Vec<_>>());
        assert!((d.positions[4].0 - 1.0).abs() < 1e-12);
        assert!(d.deviation_max < 1e-12, "{}", d.deviation_max);
        // Each state's time is when the robot was there: 0.25 m apart at 0.05 m a pose.
        assert_eq!(d.state_times, vec![0, 500, 1000, 1500, 2000]);
    }

    #[test]
    fn turning_left_in_place_is_counter_clockwise_yaw() {
        let poses = path(&(0..=30).map(|i| (0.0, 0.0, (i as f64 * 3.0).to_radians())).collect::<Vec<_>>());
        let d = discretise(&poses, SIZES);
        assert_eq!(d.actions, vec![TURN_LEFT, TURN_LEFT, TURN_LEFT, TURN_LEFT, TURN_LEFT, TURN_LEFT, STOP]);
        let right = path(&(0..=10).map(|i| (0.0, 0.0, (-(i as f64) * 3.0).to_radians())).collect::<Vec<_>>());
        assert_eq!(discretise(&right, SIZES).actions, vec![TURN_RIGHT, TURN_RIGHT, STOP]);
    }

    #[test]
    fn heading_noise_about_the_half_way_point_does_not_flip_turns() {
        // Yaw jitters between 7° and 8.5°: past half a turn step, short of the trigger.
        let poses =
            path(&(0..40).map(|i| (0.0, 0.0, if i % 2 == 0 { 7f64 } else { 8.5 }.to_radians())).collect::<Vec<_>>());
        assert_eq!(discretise(&poses, SIZES).actions, vec![STOP]);
    }

    #[test]
    fn sideways_drift_shows_in_the_deviation() {
        let poses = path(&(0..=10).map(|i| (i as f64 * 0.1, i as f64 * 0.02, 0.0)).collect::<Vec<_>>());
        let d = discretise(&poses, SIZES);
        assert_eq!(d.actions.iter().filter(|&&a| a == MOVE_FORWARD).count(), 4);
        assert!((d.deviation_max - 0.2).abs() < 0.051, "{}", d.deviation_max);
        assert!(d.deviation_mean > 0.0 && d.deviation_mean < d.deviation_max);
    }

    #[test]
    fn angles_wrap_across_pi() {
        let poses = path(&[(0.0, 0.0, 3.1), (0.0, 0.0, -3.0)]);
        // From 3.1 rad to -3.0 rad is +0.18 rad (10.5°) counter-clockwise: one left turn.
        assert_eq!(discretise(&poses, SIZES).actions, vec![TURN_LEFT, STOP]);
    }
}
