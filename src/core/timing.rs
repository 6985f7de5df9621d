//! The drawing grid: exposure slots, key placement, inbetween spacing (tsume) and the
//! streaming slot planner that turns part keys into drawings.
//!
//! Owns: [`Grid`] (output time base and exposure), [`warp`] (the spacing curve), and
//! [`Planner`] — one part's state machine: it is told keys (in time order) and how far in
//! source time keys are final (`advance`), and emits [`Drawing`]s grid frame by grid frame.
//! Offline is the same planner told everything before `finish`.
//!
//! Rules (see DESIGN.md): drawings change only on grid frames. The first source frame is a
//! drawing at grid frame 0. A key is shown from the grid frame on screen at its time
//! ([`Grid::key_frame`]; the next free one if an earlier key took it, or if live found it
//! after that frame was decided), so the key pose is on screen at the very time it happens, and replaces the exposure slot nearest to it (on a
//! tie the later slot, so the key is not flashed on ones), keeping the drawing rate about
//! `grid_fps / on`. A key crowded into the slot of the key before it (or found after its
//! slot was drawn) owes a drawing: the next inbetween that can go without a hold over two
//! exposures is left out ([`MAX_OWED`]). The other slots are inbetweens whose source time
//! is warped between the surrounding keys. The last source frame is a drawing at the grid
//! frame its time falls in.
//!
//! Pure: no clocks, no I/O; times are source seconds carried by the frames.

use serde::Serialize;

/// How many drawings crowded keys may owe at once: each leaves out one later inbetween,
/// so a burst of keys does not raise the drawing rate for long, nor empty a whole move of
/// its inbetweens.
pub const MAX_OWED: usize = 1;

/// The output time base.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Grid {
    /// Grid frames per second (24 for film).
    pub fps: f64,
    /// Exposure: a drawing every `on` grid frames (2 = twos, 3 = threes).
    pub on: u32,
}

impl Grid {
    pub fn time(&self, g: u64) -> f64 {
        g as f64 / self.fps
    }
    /// The grid frame nearest time `t`.
    pub fn nearest(&self, t: f64) -> u64 {
        (t * self.fps).round().max(0.0) as u64
    }
    /// The grid frame whose span holds `t` (the one on screen at `t`).
    pub fn floor(&self, t: f64) -> u64 {
        // A hair of tolerance so a time computed as g / fps lands on g.
        (t * self.fps + 1e-9).floor().max(0.0) as u64
    }
    /// The grid frame a key at `t` is shown from: the one on screen at `t`, so the key
    /// pose is shown at its own time (up to a grid frame early, never late).
    pub fn key_frame(&self, t: f64) -> u64 {
        self.floor(t)
    }
    /// One exposure, in seconds.
    pub fn exposure_s(&self) -> f64 {
        self.on as f64 / self.fps
    }
    /// The exposure slot a key at grid frame `g` replaces: the nearest multiple of `on`,
    /// the later one on a tie.
    pub fn replaced_slot(&self, g: u64) -> u64 {
        let on = self.on.max(1) as u64;
        let below = g / on * on;
        if (g - below) * 2 >= on {
            below + on
        } else {
            below
        }
    }
    pub fn is_slot(&self, g: u64) -> bool {
        g.is_multiple_of(self.on.max(1) as u64)
    }
}

/// The spacing curve: even parameter `u` ∈ [0, 1] between two keys → warped fraction of the
/// source time between them. Inbetweens before the split `c` follow the first key's weight
/// `wa`, after it the second's `wb`; weight 0 is even spacing, larger pulls the inbetweens
/// toward that key (slow out of `a`, slow into `b`). `c` is 0.5 (the nearer key) or the
/// position of a wall frame between the keys. Monotone, `warp(0) = 0`, `warp(1) = 1`,
/// `warp(c) = c`.
pub fn warp(u: f64, c: f64, wa: f64, wb: f64) -> f64 {
    zoned_warp(u, c, wa, wb, 1.0)
}

/// How far (seconds) from a key its spacing reaches: inbetweens within this of a key are
/// bunched toward it; further out, a long move between two far keys is spaced evenly, as it
/// happens (an ease spread over two seconds would show the middle of the move far from
/// where it is).
pub const EASE_REACH_S: f64 = 0.25;

/// [`warp`] for keys `span_s` seconds apart: each side eases only within
/// [`EASE_REACH_S`] of its key and is even beyond. The same as [`warp`] when the keys are
/// close enough that each side lies within the reach.
pub fn eased(u: f64, c: f64, wa: f64, wb: f64, span_s: f64) -> f64 {
    let reach = if span_s > 0.0 {
        EASE_REACH_S / span_s
    } else {
        1.0
    };
    zoned_warp(u, c, wa, wb, reach)
}

/// The spacing curve with each side's ease confined to `zone` (a fraction of the interval)
/// next to its key: `c·(u/c)^p` becomes `z·(u/z)^p` on `[0, z]`, `z = min(c, zone)`, and
/// the identity between the two zones. Continuous and monotone.
fn zoned_warp(u: f64, c: f64, wa: f64, wb: f64, zone: f64) -> f64 {
    let u = u.clamp(0.0, 1.0);
    let c = c.clamp(1e-6, 1.0 - 1e-6);
    let pa = 1.0 + 2.0 * wa.clamp(0.0, 1.0);
    let pb = 1.0 + 2.0 * wb.clamp(0.0, 1.0);
    let za = c.min(zone);
    let zb = (1.0 - c).min(zone);
    if u <= za {
        za * (u / za).powf(pa)
    } else if u >= 1.0 - zb {
        1.0 - zb * ((1.0 - u) / zb).powf(pb)
    } else {
        u
    }
}

/// What a drawing is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum DrawingKind {
    First,
    Key,
    Inbetween,
    Last,
}

/// One drawing of one part: shown from `grid_frame` until the part's next drawing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Drawing {
    pub part: usize,
    pub grid_frame: u64,
    /// Source time (seconds) of the pose shown.
    pub source_time: f64,
    pub kind: DrawingKind,
}

/// How inbetweens are placed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Inbetweens {
    /// Fill the exposure grid.
    Auto,
    /// This many between each pair of keys (the paper's animator-chosen count).
    Count(u32),
}

/// A key as the planner sees it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PlanKey {
    /// Source time of the key pose.
    pub time: f64,
    /// Spacing weight in [0, 1].
    pub weight: f64,
    /// Grid frames the key is held at least (0 = normal).
    pub hold: u64,
    /// Source time of the wall frame between the previous key and this one, if any.
    pub wall_before: Option<f64>,
}

#[derive(Debug, Clone, Copy)]
struct Anchor {
    g: u64,
    time: f64,
    weight: f64,
    hold_until: u64,
}

/// One part's slot planner.
#[derive(Debug, Clone)]
pub struct Planner {
    part: usize,
    grid: Grid,
    inbetweens: Inbetweens,
    first_weight: f64,
    /// The last drawing decided that is a key or the first.
    anchor: Option<Anchor>,
    /// Keys told but not yet drawn, with their grid frames, in order.
    queue: std::collections::VecDeque<(u64, PlanKey)>,
    /// The grid frame of the last key assigned (for collisions).
    last_key_g: Option<u64>,
    /// Next grid frame not yet decided.
    next_g: u64,
    /// Slots chosen for `Inbetweens::Count` between the anchor and the next key.
    counted: Vec<u64>,
    finished: bool,
    /// The grid frames of crowded keys that owe a drawing (at most [`MAX_OWED`]), oldest
    /// first: paid by an inbetween after them.
    owed: std::collections::VecDeque<u64>,
    /// The grid frame of the last inbetween drawn.
    last_inbetween: u64,
}

impl Planner {
    pub fn new(part: usize, grid: Grid, inbetweens: Inbetweens, first_weight: f64) -> Planner {
        Planner {
            part,
            grid,
            inbetweens,
            first_weight,
            anchor: None,
            queue: Default::default(),
            last_key_g: None,
            next_g: 0,
            counted: Vec::new(),
            finished: false,
            owed: Default::default(),
            last_inbetween: 0,
        }
    }

    pub fn grid(&self) -> Grid {
        self.grid
    }

    /// The first grid frame not yet decided: every drawing before it has been emitted.
    pub fn undecided(&self) -> u64 {
        if self.finished {
            u64::MAX
        } else {
            self.next_g
        }
    }

    /// Changes the exposure from the next undecided grid frame on (live control).
    pub fn set_exposure(&mut self, on: u32) {
        self.grid.on = on.max(1);
    }

    pub fn set_first_weight(&mut self, w: f64) {
        self.first_weight = w;
    }

    /// Whether a key at `time` would be drawn within one grid frame of it (keys crowding
    /// closer than that push each other further).
    /// A take ending at `end_time` (when known) has no grid frame after its last, and its
    /// last grid frame shows the take's last pose: a key there (before the last frame) is
    /// left to it.
    pub fn fits(&self, time: f64, end_time: Option<f64>) -> bool {
        let mut g = self.grid.key_frame(time).max(1).max(self.next_g);
        if let Some(l) = self.last_key_g {
            g = g.max(l + 1);
        }
        (self.grid.time(g) - time).abs() <= 1.0 / self.grid.fps + 1e-9
            && end_time.is_none_or(|t| g < self.grid.floor(t) || time >= t)
    }

    /// Whether a key at `time` would replace an exposure slot no earlier key replaced: a
    /// key that shares its slot with the key before it is a drawing more than the
    /// exposure's rate (mixed exposure).
    pub fn slot_free(&self, time: f64) -> bool {
        let mut g = self.grid.key_frame(time).max(1).max(self.next_g);
        if let Some(l) = self.last_key_g {
            g = g.max(l + 1);
        }
        let last = self.last_key_g.or(self.anchor.map(|a| a.g)).unwrap_or(0);
        self.grid.replaced_slot(g) != self.grid.replaced_slot(last)
    }

    /// Whether a key crowded into a taken slot could still owe its drawing (no drawing is
    /// owed already): otherwise it would raise the drawing rate.
    pub fn can_owe(&self) -> bool {
        self.owed.len() < MAX_OWED
    }

    /// Tells the planner a key (times must not decrease). Keys at or before the first
    /// drawing's time still get their own grid frame (the one after).
    pub fn push_key(&mut self, key: PlanKey) {
        // A key can never land on a grid frame already decided.
        let mut g = self.grid.key_frame(key.time).max(1).max(self.next_g);
        if let Some(last) = self.last_key_g {
            if g <= last {
                // Crowded: this key goes after the last one, or the last one (if still
                // undecided, with room before it) steps back — whichever keeps both keys
                // nearer their times; either way neither moves more than one grid frame.
                g = last + 1;
                let before = if self.queue.len() >= 2 {
                    self.queue[self.queue.len() - 2].0
                } else {
                    self.anchor.map_or(0, |a| a.g)
                };
                let room = last >= 2 && last > self.next_g && last - 1 > before;
                if let (true, Some(back)) = (room, self.queue.back_mut()) {
                    let dev = |g: u64, t: f64| (g as f64 / self.grid.fps - t).abs();
                    let stay = dev(last, back.1.time).max(dev(last + 1, key.time));
                    let step = dev(last - 1, back.1.time).max(dev(last, key.time));
                    if step < stay {
                        back.0 = last - 1;
                        g = last;
                    }
                }
            }
        }
        // A drawing more than the exposure's rate: the key shares its slot with the key
        // before, or its slot was drawn as an inbetween before the key was known (live).
        let slot = self.grid.replaced_slot(g);
        let before = self.last_key_g.or(self.anchor.map(|a| a.g)).unwrap_or(0);
        let crowded = before > 0 && self.grid.replaced_slot(before) == slot;
        let late = slot > before && slot < self.next_g && self.last_inbetween == slot;
        if (crowded || late) && self.owed.len() < MAX_OWED {
            self.owed.push_back(g);
        }
        self.last_key_g = Some(g);
        self.queue.push_back((g, key));
    }

    /// Emits every drawing that can be decided when keys are final up to source time
    /// `known_until` and the source has reached `source_now`.
    pub fn advance(&mut self, known_until: f64, source_now: f64, out: &mut Vec<Drawing>) {
        self.run(known_until, source_now, None, out);
    }

    /// The stream ended at source time `last_time`: emits everything up to the last drawing.
    pub fn finish(&mut self, last_time: f64, out: &mut Vec<Drawing>) {
        if self.finished {
            return;
        }
        self.run(f64::INFINITY, last_time, Some(last_time), out);
        self.finished = true;
    }

    fn run(
        &mut self,
        known_until: f64,
        source_now: f64,
        last: Option<f64>,
        out: &mut Vec<Drawing>,
    ) {
        let g_last = last.map(|t| self.grid.floor(t));
        if self.anchor.is_none() {
            out.push(Drawing {
                part: self.part,
                grid_frame: 0,
                source_time: 0.0,
                kind: DrawingKind::First,
            });
            self.anchor = Some(Anchor {
                g: 0,
                time: 0.0,
                weight: self.first_weight,
                hold_until: 0,
            });
            self.next_g = 1;
        }
        loop {
            let g = self.next_g;
            if let Some(gl) = g_last {
                if g > gl {
                    break;
                }
            } else {
                // A grid frame is decided once keys up to its own time are final: a key
                // within its span found later (live, at the edge of the delay) is shown from
                // the next one, within a grid frame of its time, rather than waiting for it
                // (which would add half a grid frame to the live delay). A key found later
                // than the slot it would have replaced gets a drawing of its own (mixed
                // exposure).
                let need = self.grid.time(g);
                if need > known_until || self.grid.time(g) > source_now {
                    break;
                }
                if matches!(self.inbetweens, Inbetweens::Count(_)) && self.queue.is_empty() {
                    // Counted inbetweens need the next key; wait for it.
                    break;
                }
            }
            let anchor = self.anchor.expect("set above");
            let next_key = self.queue.front().copied();
            if let Some((gk, key)) = next_key {
                if gk == g {
                    self.queue.pop_front();
                    out.push(Drawing {
                        part: self.part,
                        grid_frame: g,
                        source_time: key.time,
                        kind: DrawingKind::Key,
                    });
                    self.anchor = Some(Anchor {
                        g,
                        time: key.time,
                        weight: key.weight,
                        hold_until: g + key.hold,
                    });
                    self.counted.clear();
                    self.next_g += 1;
                    continue;
                }
            }
            if Some(g) == g_last {
                let t = last.unwrap_or(0.0);
                if g > anchor.g && next_key.is_none_or(|(gk, _)| gk > g) {
                    out.push(Drawing {
                        part: self.part,
                        grid_frame: g,
                        source_time: t,
                        kind: DrawingKind::Last,
                    });
                }
                self.next_g += 1;
                continue;
            }
            if g >= anchor.hold_until && self.is_inbetween_slot(g, &anchor, next_key) {
                // An owed drawing is this inbetween, when leaving it out holds the drawing
                // before for at most two exposures and no key follows on the next frame.
                let on = self.grid.on.max(1) as u64;
                let shown = self.last_inbetween.max(anchor.g);
                if self.owed.front().is_some_and(|&k| k < g)
                    && g + on <= shown + 2 * on
                    && next_key.is_none_or(|(gk, _)| gk > g + 1)
                {
                    self.owed.pop_front();
                    self.next_g += 1;
                    continue;
                }
                self.last_inbetween = g;
                let t = self.inbetween_time(g, &anchor, next_key, source_now, last);
                out.push(Drawing {
                    part: self.part,
                    grid_frame: g,
                    source_time: t,
                    kind: DrawingKind::Inbetween,
                });
            }
            self.next_g += 1;
        }
    }

    fn is_inbetween_slot(&mut self, g: u64, a: &Anchor, next: Option<(u64, PlanKey)>) -> bool {
        match self.inbetweens {
            Inbetweens::Auto => {
                if !self.grid.is_slot(g) || g == a.g {
                    return false;
                }
                // The slot an adjacent key replaced is not an inbetween.
                let replaced_by_prev = a.g > 0 && self.grid.replaced_slot(a.g) == g;
                let replaced_by_next = next.is_some_and(|(gk, _)| self.grid.replaced_slot(gk) == g);
                !replaced_by_prev && !replaced_by_next
            }
            Inbetweens::Count(n) => {
                let gb = match next {
                    Some((gk, _)) => gk,
                    None => return false,
                };
                if self.counted.is_empty() && n > 0 {
                    let span = gb - a.g;
                    let mut v: Vec<u64> = (1..=n as u64)
                        .map(|j| a.g + ((span * j) as f64 / (n as f64 + 1.0)).round() as u64)
                        .filter(|&x| x > a.g && x < gb)
                        .collect();
                    v.dedup();
                    self.counted = v;
                }
                self.counted.contains(&g)
            }
        }
    }

    fn inbetween_time(
        &self,
        g: u64,
        a: &Anchor,
        next: Option<(u64, PlanKey)>,
        source_now: f64,
        last: Option<f64>,
    ) -> f64 {
        let (gb, tb, wb, wall) = match (next, last) {
            (Some((gk, k)), _) => (gk, k.time, k.weight, k.wall_before),
            // After the last key, ease out of it toward the end of the take.
            (None, Some(t_end)) => (self.grid.floor(t_end).max(a.g + 1), t_end, 0.0, None),
            // The next key is not known yet: even spacing, the pose at the slot's own time.
            (None, None) => return self.grid.time(g).clamp(a.time, source_now),
        };
        if gb <= a.g || tb <= a.time {
            return a.time;
        }
        let u = (g - a.g) as f64 / (gb - a.g) as f64;
        let c = wall
            .filter(|&w| w > a.time && w < tb)
            .map_or(0.5, |w| (w - a.time) / (tb - a.time));
        // Filling the grid, the ease reaches a quarter second from each key; an animator's
        // counted inbetweens are spaced over the whole interval, as the paper does.
        let f = match self.inbetweens {
            Inbetweens::Auto => eased(u, c, a.weight, wb, tb - a.time),
            Inbetweens::Count(_) => warp(u, c, a.weight, wb),
        };
        a.time + f * (tb - a.time)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plan(keys: &[f64], end: f64, on: u32, inb: Inbetweens) -> Vec<Drawing> {
        let mut p = Planner::new(0, Grid { fps: 24.0, on }, inb, 0.5);
        for &t in keys {
            p.push_key(PlanKey {
                time: t,
                weight: 0.5,
                hold: 0,
                wall_before: None,
            });
        }
        let mut out = Vec::new();
        p.finish(end, &mut out);
        out
    }

    #[test]
    fn threes_without_keys_is_eight_a_second() {
        let d = plan(&[], 2.0, 3, Inbetweens::Auto);
        let frames: Vec<u64> = d.iter().map(|d| d.grid_frame).collect();
        assert_eq!(
            frames,
            vec![0, 3, 6, 9, 12, 15, 18, 21, 24, 27, 30, 33, 36, 39, 42, 45, 48]
        );
        assert_eq!(d[0].kind, DrawingKind::First);
        assert_eq!(d.last().unwrap().kind, DrawingKind::Last);
    }

    #[test]
    fn a_key_replaces_its_nearest_slot() {
        // 0.30 s → grid 7 (7.2, on screen from 7); nearest slot 6 is replaced.
        let d = plan(&[0.30], 1.0, 3, Inbetweens::Auto);
        let frames: Vec<(u64, DrawingKind)> = d.iter().map(|d| (d.grid_frame, d.kind)).collect();
        assert!(frames.contains(&(7, DrawingKind::Key)));
        assert!(!frames.iter().any(|f| f.0 == 6));
        assert!(frames.contains(&(3, DrawingKind::Inbetween)));
        assert!(frames.contains(&(9, DrawingKind::Inbetween)));
        let key = d.iter().find(|d| d.kind == DrawingKind::Key).unwrap();
        assert_eq!(key.source_time, 0.30);
    }

    #[test]
    fn a_key_is_on_screen_at_its_own_time() {
        // 0.29 s is grid 6.96: the key is shown from grid frame 6, so at 0.29 s the screen
        // shows it (the nearest frame, 7, would show it 12 ms late).
        for (t, g) in [(0.29, 6), (0.25, 6), (0.2917, 7), (1.0 / 24.0 * 10.0, 10)] {
            let d = plan(&[t], 1.0, 3, Inbetweens::Auto);
            let key = d.iter().find(|d| d.kind == DrawingKind::Key).unwrap();
            assert_eq!(key.grid_frame, g, "{t}");
            assert!(key.grid_frame as f64 / 24.0 <= t + 1e-9, "{t}");
        }
    }

    /// Live, a grid frame is decided once the keys up to its own time are final (not half a
    /// grid frame past it, which added to every stream's delay); a key in its span found
    /// after it was decided is shown from the next grid frame, within a grid frame of its
    /// time.
    #[test]
    fn a_grid_frame_is_decided_once_keys_up_to_its_time_are_known() {
        let mut p = Planner::new(0, Grid { fps: 24.0, on: 3 }, Inbetweens::Auto, 0.5);
        let mut out = Vec::new();
        let g6 = 6.0 / 24.0;
        p.advance(g6 - 1e-6, 1.0, &mut out);
        assert_eq!(p.undecided(), 6, "grid 6 waits for the keys up to its time");
        p.advance(g6, 1.0, &mut out);
        assert_eq!(p.undecided(), 7, "keys known to grid 6's time decide it");
        assert_eq!(out.last().unwrap().grid_frame, 6);
        // A key at 6.4 grid frames, found now: grid 7, 25 ms after its time.
        let t = 6.4 / 24.0;
        assert!(p.fits(t, None));
        p.push_key(PlanKey {
            time: t,
            weight: 0.5,
            hold: 0,
            wall_before: None,
        });
        p.advance(8.0 / 24.0, 1.0, &mut out);
        let key = out.iter().find(|d| d.kind == DrawingKind::Key).unwrap();
        assert_eq!(key.grid_frame, 7);
        assert_eq!(key.source_time, t);
    }

    #[test]
    fn a_key_crowded_into_a_slot_owes_a_drawing() {
        // Keys at grid 6 and 7 both replace slot 6: the second owes a drawing, so the next
        // inbetween (9) is left out, once.
        let d = plan(&[6.2 / 24.0, 7.2 / 24.0], 2.0, 3, Inbetweens::Auto);
        let frames: Vec<u64> = d.iter().map(|d| d.grid_frame).collect();
        assert!(frames.contains(&6) && frames.contains(&7), "{frames:?}");
        let inb: Vec<u64> = d
            .iter()
            .filter(|d| d.kind == DrawingKind::Inbetween)
            .map(|d| d.grid_frame)
            .collect();
        // Without the debt: 3, 9, 12, … 45; with it 9 is left out: the key at 7 holds 5
        // frames (within two exposures), and every later slot is drawn.
        assert_eq!(inb[..2], [3, 12], "{frames:?}");
        assert!(inb.contains(&15) && inb.contains(&45), "{inb:?}");
        // The drawing rate over the take is that of threes, not one more.
        let plain = plan(&[], 2.0, 3, Inbetweens::Auto).len();
        assert_eq!(d.len(), plain, "{frames:?}");
    }

    #[test]
    fn crowded_keys_take_the_next_frame() {
        let d = plan(&[0.5, 0.51], 1.0, 3, Inbetweens::Auto);
        let keys: Vec<u64> = d
            .iter()
            .filter(|d| d.kind == DrawingKind::Key)
            .map(|d| d.grid_frame)
            .collect();
        assert_eq!(keys, vec![12, 13]);
    }

    #[test]
    fn counted_inbetweens() {
        let d = plan(&[1.0], 1.0, 3, Inbetweens::Count(3));
        let ib: Vec<u64> = d
            .iter()
            .filter(|d| d.kind == DrawingKind::Inbetween)
            .map(|d| d.grid_frame)
            .collect();
        assert_eq!(ib, vec![6, 12, 18]);
        // Eased toward both keys: the first inbetween is closer to key 0 than even spacing.
        let first_ib = d.iter().find(|d| d.kind == DrawingKind::Inbetween).unwrap();
        assert!(first_ib.source_time < 0.25);
    }

    #[test]
    fn warp_basics() {
        for &(c, wa, wb) in &[(0.5, 0.0, 0.0), (0.5, 1.0, 0.3), (0.2, 0.7, 0.9)] {
            assert_eq!(warp(0.0, c, wa, wb), 0.0);
            assert!((warp(1.0, c, wa, wb) - 1.0).abs() < 1e-12);
            assert!((warp(c, c, wa, wb) - c).abs() < 1e-12);
        }
        assert!((warp(0.3, 0.5, 0.0, 0.0) - 0.3).abs() < 1e-12);
        assert!(warp(0.25, 0.5, 0.5, 0.5) < 0.25);
        assert!(warp(0.75, 0.5, 0.5, 0.5) > 0.75);
    }
}
