//! The samples of an episode: one training sample per step, with the released history
//! rule, the action taken, the previous action and the next frame.

use crate::episode::{Episode, NO_PREVIOUS_ACTION, STOP};

/// The released FutureNav/JanusVLN history length: 8 past frames plus the current one.
pub const DEFAULT_MAX_HISTORY: usize = 8;

/// The evaluation prompt of the released agent; `{instruction}` is replaced.
pub const DEFAULT_PROMPT: &str = "These images are your historical observations and your current observation.\n Your task is to {instruction} \n You should take one of the following actions:\n MOVE_FORWARD\n TURN_LEFT\n TURN_RIGHT\n STOP.";

/// A planned sample; frame numbers index the episode's trajectory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PlannedStep {
    pub step: u32,
    pub action: u8,
    /// The action that led from frame t−1 to frame t; −1 at the start.
    pub prev_action: i8,
    /// History frames, the current frame last.
    pub history: Vec<u32>,
    /// Frame t+1; the current frame for a final STOP; None when there is no such frame.
    pub next_frame: Option<u32>,
}

/// Frames shown at step `t`: `0..=t` while `t <= max_history`, else
/// `floor(linspace(0, t, max_history + 1))` computed as numpy does, the current frame last.
pub fn history_frames(t: usize, max_history: usize) -> Vec<u32> {
    if max_history == 0 {
        return vec![t as u32];
    }
    if t <= max_history {
        return (0..=t as u32).collect();
    }
    let step = t as f64 / max_history as f64;
    let mut frames: Vec<u32> = (0..max_history).map(|i| (i as f64 * step).floor() as u32).collect();
    frames.push(t as u32);
    frames
}

/// How many history entries an episode of `steps` steps writes (the sum of
/// `history_frames(t, max_history).len()` over its steps), without planning it.
pub fn history_entries(steps: usize, max_history: usize) -> u64 {
    if max_history == 0 {
        return steps as u64; // the current frame alone
    }
    let early = steps.min(max_history + 1) as u64; // step t <= max_history shows t + 1 frames
    let later = steps.saturating_sub(max_history + 1) as u64; // the rest show max_history + 1
    early * (early + 1) / 2 + later * (max_history as u64 + 1)
}

pub fn plan_episode(episode: &Episode, n_frames: usize, max_history: usize) -> Vec<PlannedStep> {
    let n = episode.actions.len();
    (0..n)
        .map(|t| {
            let action = episode.actions[t];
            let history = match &episode.chat {
                Some(steps) => steps[t].history.clone(),
                None => history_frames(t, max_history),
            };
            let taken = episode.taken.as_deref().unwrap_or(&episode.actions);
            // Frame t+1 follows from the action taken; where that is not the label, the frame
            // is no outcome of the labelled action (no forward target).
            let next_frame = if taken[t] != action {
                None
            } else if t + 1 < n_frames {
                Some(t as u32 + 1)
            } else if action == STOP {
                Some(t as u32)
            } else {
                None
            };
            PlannedStep {
                step: t as u32,
                action,
                prev_action: if t == 0 { NO_PREVIOUS_ACTION } else { taken[t - 1] as i8 },
                history,
                next_frame,
            }
        })
        .collect()
}

/// The human turn for a sample: one `<image>` per frame, then the prompt.
pub fn render_prompt(template: &str, instruction: &str, n_images: usize) -> String {
    let mut text = "<image>\n".repeat(n_images);
    text.push_str(&template.replace("{instruction}", instruction));
    text
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn history_entries_count_what_planning_writes() {
        for max_history in [0, 1, 3, 8] {
            for steps in 0..40 {
                let planned: u64 = (0..steps).map(|t| history_frames(t, max_history).len() as u64).sum();
                assert_eq!(history_entries(steps, max_history), planned, "{steps} steps, max_history {max_history}");
            }
        }
    }

    #[test]
    fn history_follows_the_released_rule() {
        assert_eq!(history_frames(0, 8), vec![0]);
        assert_eq!(history_frames(8, 8), (0..=8).collect::<Vec<_>>());
        // numpy: np.linspace(0, 20, 9).astype(int) = [0, 2, 5, 7, 10, 12, 15, 17, 20]
        assert_eq!(history_frames(20, 8), vec![0, 2, 5, 7, 10, 12, 15, 17, 20]);
        assert_eq!(history_frames(9, 8), vec![0, 1, 2, 3, 4, 5, 6, 7, 9]);
        assert_eq!(history_frames(7, 3), vec![0, 2, 4, 7]);
    }

    fn episode(actions: Vec<u8>) -> Episode {
        Episode {
            id: "1".into(),
            trajectory: 0,
            instruction: "go".into(),
            actions,
            taken: None,
            scene_id: None,
            trajectory_id: None,
            extra: Default::default(),
            chat: None,
        }
    }

    #[test]
    fn previous_action_and_next_frame() {
        let plan = plan_episode(&episode(vec![1, 2, 0]), 3, 8);
        assert_eq!(plan.iter().map(|s| s.prev_action).collect::<Vec<_>>(), vec![-1, 1, 2]);
        // The final STOP's next frame is the current one.
        assert_eq!(plan.iter().map(|s| s.next_frame).collect::<Vec<_>>(), vec![Some(1), Some(2), Some(2)]);
    }

    #[test]
    fn taken_actions_give_the_previous_action_and_cut_the_next_frame_where_they_are_not_the_label() {
        // The expert said LEFT at frame 1 but the policy went FORWARD: frame 2 is its outcome.
        let dagger = Episode { taken: Some(vec![1, 1, 3, 0]), ..episode(vec![1, 2, 3, 0]) };
        let plan = plan_episode(&dagger, 4, 8);
        assert_eq!(plan.iter().map(|s| s.action).collect::<Vec<_>>(), vec![1, 2, 3, 0]);
        assert_eq!(plan.iter().map(|s| s.prev_action).collect::<Vec<_>>(), vec![-1, 1, 1, 3]);
        assert_eq!(plan.iter().map(|s| s.next_frame).collect::<Vec<_>>(), vec![Some(1), None, Some(3), Some(3)]);
    }
}
