//! The readings of "the path turns" over a whole take, in batch form, for judging a limited
//! animation rather than for keying it: the turn reading `koma score` rates against
//! ([`turns_batch`]) and the two checking readings with thresholds of their own
//! ([`point_turns_batch`], [`reversals_batch`]), each a non-maximum suppression of its
//! per-frame score. Pure: whole paths in, frame indices out.

use glam::DVec3;

use super::{turn, JUDGE_MIN_TURN_RAD};

/// The judge's extremes of a whole path (`path[t]` = the limb points at frame `t`) at a
/// scale of `half` frames each side: local maxima of the direction change of the pose path
/// — the angle between `X(t) − X(t−h)` and `X(t+h) − X(t)` — of at least
/// [`JUDGE_MIN_TURN_RAD`], where the larger of the two displacements is at least
/// [`JUDGE_MIN_MOVE_BH`](super::JUDGE_MIN_MOVE_BH) (RMS over the points), at least `half` frames apart (the larger
/// turn kept).
pub fn turns_batch(path: &[Vec<DVec3>], half: usize) -> Vec<usize> {
    let n = path.len();
    if n < 3 {
        return Vec::new();
    }
    let mut value = vec![0.0; n];
    for (t, v) in value.iter_mut().enumerate().take(n - 1).skip(1) {
        let (a, b) = (t.saturating_sub(half), (t + half).min(n - 1));
        *v = turn(
            path[a]
                .iter()
                .zip(&path[t])
                .zip(&path[b])
                .map(|((pa, px), pb)| (*pa, *px, *pb)),
        );
    }
    let mut peaks = vec![0.0; n];
    for t in 1..n - 1 {
        let v = value[t];
        if v >= JUDGE_MIN_TURN_RAD && v > value[t - 1] && v >= value[t + 1] {
            peaks[t] = v;
        }
    }
    suppress(&peaks, half)
}

/// The per-point reading of a whole path at `half` frames each side: frames where any one
/// limb point's own path turns — the angle between its move into `t` and out of it — by at
/// least 60° at a local maximum, while that point moves at least 0.02 body heights; at least
/// `half` frames apart (the larger turn kept). For checking the keying only.
#[allow(clippy::needless_range_loop)] // frames and points index the same path
pub fn point_turns_batch(path: &[Vec<DVec3>], half: usize) -> Vec<usize> {
    let n = path.len();
    if n < 3 {
        return Vec::new();
    }
    let mut best = vec![0.0f64; n];
    let mut turn = vec![0.0; n];
    for k in 0..path[0].len() {
        for t in 1..n - 1 {
            let (a, b) = (t.saturating_sub(half), (t + half).min(n - 1));
            let (u, v) = (path[t][k] - path[a][k], path[b][k] - path[t][k]);
            let (lu, lv) = (u.length(), v.length());
            turn[t] = if lu.max(lv) < 0.02 || lu == 0.0 || lv == 0.0 {
                0.0
            } else {
                (u.dot(v) / (lu * lv)).clamp(-1.0, 1.0).acos()
            };
        }
        for t in 1..n - 1 {
            if turn[t] >= std::f64::consts::FRAC_PI_3
                && turn[t] > turn[t - 1]
                && turn[t] >= turn[t + 1]
            {
                best[t] = best[t].max(turn[t]);
            }
        }
    }
    suppress(&best, half)
}

/// The reversals reading of a whole path at `half` frames each side: frames where a
/// coordinate (heading frame) of a limb point is the highest or lowest within `±half` and
/// stands at least 0.03 body heights out of both window ends — the far end of a punch, the
/// top of a swing, a foot at its most forward; at least `half` frames apart (the larger kept).
/// For checking the keying only.
pub fn reversals_batch(path: &[Vec<DVec3>], half: usize) -> Vec<usize> {
    let n = path.len();
    if n < 3 {
        return Vec::new();
    }
    let mut best = vec![0.0f64; n];
    for k in 0..path[0].len() {
        for ax in 0..3 {
            for t in 1..n - 1 {
                let (a, b) = (t.saturating_sub(half), (t + half).min(n - 1));
                let x = path[t][k][ax];
                let window = path[a..=b].iter().map(|p| p[k][ax]);
                let (lo, hi) = window.fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
                    (l.min(v), h.max(v))
                });
                let (ea, eb) = (path[a][k][ax], path[b][k][ax]);
                let stand = if x >= hi {
                    (x - ea).min(x - eb)
                } else if x <= lo {
                    (ea - x).min(eb - x)
                } else {
                    0.0
                };
                if stand >= 0.03 {
                    best[t] = best[t].max(stand);
                }
            }
        }
    }
    suppress(&best, half)
}

/// Non-maximum suppression: the frames with a positive score, the largest first, each at
/// least `half` frames from every one kept; in time order.
fn suppress(score: &[f64], half: usize) -> Vec<usize> {
    let mut cand: Vec<usize> = (0..score.len()).filter(|&t| score[t] > 0.0).collect();
    cand.sort_by(|&a, &b| score[b].total_cmp(&score[a]).then(a.cmp(&b)));
    let mut kept: Vec<usize> = Vec::new();
    for t in cand {
        if kept.iter().all(|&k| k.abs_diff(t) >= half) {
            kept.push(t);
        }
    }
    kept.sort_unstable();
    kept
}
