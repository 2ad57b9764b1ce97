//! The 26 interaction classes as motion programs. Person `a` is the actor of an asymmetric
//! class (or the first person of a symmetric one), `b` the receiver; the receiver's reactions
//! start at the contact frame, never before.

use std::f64::consts::PI;

use glam::DVec3;

use super::rng::Rng;
use super::script::{heading_of, wrap, Env, Person, Snap, Style, FPS, LEFT, RIGHT};
use crate::motion::classes::CLASSES;
use crate::motion::skeleton::{Pose, HEAD, L_FOOT, L_HIP, L_SHOULDER, R_FOOT, R_HIP, R_SHOULDER, SPINE3};

pub(super) const UP: DVec3 = DVec3::Y;

/// A generated interaction, actor (or first person) first.
pub struct Interaction {
    pub persons: [Vec<Pose>; 2],
    /// Frame at which the actor touches the receiver, for classes with a clear contact.
    pub contact: Option<usize>,
}

/// Nominal duration (seconds) and initial distance range (metres) per class.
fn layout(ntu_action: u32) -> (f64, f64, f64) {
    match ntu_action {
        59 => (4.0, 2.8, 4.2),
        60 => (4.0, 0.8, 1.2),
        54 | 110 | 115 => (3.0, 1.0, 2.2),
        114 => (4.5, 0.9, 1.1),
        116 => (4.5, 1.0, 1.6),
        112 => (2.5, 0.8, 2.0),
        50 | 51 | 52 | 106 | 109 | 111 => (3.0, 0.8, 2.0),
        55 | 113 | 117 | 107 | 120 => (4.0, 0.8, 2.0),
        119 => (4.5, 0.8, 1.5),
        _ => (3.5, 0.8, 2.0),
    }
}

struct Scene {
    a: Person,
    b: Person,
    /// Index of the last frame, as f64 for time fractions.
    last: f64,
    /// Extra frames at the start for walking in from far away; the program's time fractions
    /// cover the frames after them, so that the action keeps its tempo.
    pre: f64,
    /// This performance's timing: the action's fraction x happens at `onset + x * span` of the
    /// frames after `pre` (a late start leaves idle time before, a short span idle time after).
    onset: f64,
    span: f64,
    /// How many frames after the contact the receiver starts to react.
    react: f64,
    /// 1 for a full performance; below 1 a hesitant one, whose reaches stop short (no contact)
    /// and whose receiver reacts that much less.
    effort: f64,
}

impl Scene {
    /// Frame at fraction `x` of the action.
    fn t(&self, x: f64) -> f64 {
        self.pre + (self.onset + x * self.span) * (self.last - self.pre)
    }

    /// Start frame of a walk that begins at fraction `x`: walks may use the extra frames.
    fn t_walk(&self, x: f64) -> f64 {
        x * (self.last - self.pre)
    }

    /// The first frame at or after fraction `x` (so that an envelope peaking at `x` is at its
    /// peak there).
    fn frame(&self, x: f64) -> usize {
        self.t(x).ceil().clamp(0.0, self.last) as usize
    }

    /// Unit vector from a to b on the floor at frame `f`.
    fn axis(&self, f: usize) -> DVec3 {
        (self.b.ground(f) - self.a.ground(f)).normalize_or(DVec3::Z)
    }

    /// The actor walks to `dist` from the receiver, facing them.
    fn approach(&mut self, x0: f64, x1: f64, dist: f64) {
        let f = self.t_walk(x0).round() as usize;
        let axis = self.axis(f);
        let to = self.b.ground(f) - axis * dist;
        self.a.go_to(self.t_walk(x0), self.t(x1), to, heading_of(axis));
    }

    /// Both walk towards their midpoint until `dist` apart, facing each other.
    fn meet(&mut self, x0: f64, x1: f64, dist: f64) {
        let f = self.t_walk(x0).round() as usize;
        let axis = self.axis(f);
        let mid = (self.a.ground(f) + self.b.ground(f)) * 0.5;
        let (t0, t1) = (self.t_walk(x0), self.t(x1));
        self.a.go_to(t0, t1, mid - axis * dist * 0.5, heading_of(axis));
        self.b.go_to(t0, t1, mid + axis * dist * 0.5, heading_of(-axis));
    }

    /// Midpoint between the two at frame `f`, `height` above the floor.
    fn mid(&self, f: usize, height: f64) -> DVec3 {
        (self.a.ground(f) + self.b.ground(f)) * 0.5 + UP * height
    }

    fn env(&self, a: f64, b: f64, c: f64, d: f64) -> Env {
        Env::bump(self.t(a), self.t(b), self.t(c), self.t(d))
    }

    fn step_env(&self, a: f64, b: f64) -> Env {
        Env::step(self.t(a), self.t(b))
    }

    /// The receiver staggers back along the a->b axis by `dist`, leaning back, from frame `c`.
    fn recoil(&mut self, c: usize, dist: f64, lean: f64) {
        let axis = self.axis(c);
        let c = c as f64 + self.react;
        let secs = |s: f64| s * FPS;
        self.b.shift(Env::step(c, c + secs(0.6)), axis * dist * self.effort);
        self.b.adjust(Env::bump(c, c + secs(0.2), c + secs(0.4), c + secs(1.2)), |s, w| {
            s.lean -= lean * w;
            s.arms[0].spread += 0.4 * w;
            s.arms[1].spread += 0.4 * w;
        });
    }
}

/// A strike with `arm`: approach, wind up (`high` above the shoulder), strike the receiver's
/// head, or with probability `shoulder` the shoulder, once or twice (one blow in four goes to
/// the chest instead). `bend` is how likely the receiver doubles over rather than reeling back.
/// Returns the contact.
fn strike(sc: &mut Scene, rng: &mut Rng, arm: usize, j: f64, high: f64, shoulder_odds: f64, bend: f64) -> Option<usize> {
    let target_side = if arm == RIGHT { L_SHOULDER } else { R_SHOULDER };
    let twice = rng.chance(0.3);
    let target = if rng.chance(0.25) { SPINE3 } else if rng.chance(shoulder_odds) { target_side } else { HEAD };
    // Close enough for the arm to land on the head; a little further for the body.
    sc.approach(0.05, 0.3 + j, if target == HEAD { rng.range(0.4, 0.48) } else { rng.range(0.45, 0.58) });
    let (aj, bj) = (sc.a.snap(), sc.b.snap());
    let c = sc.frame(0.48 + j);
    let wind = |f: usize| aj[f][shoulder(arm)] - aj.fw[f] * wind_back(high) + UP * (0.05 + high);
    let hit = |f: usize| bj[f][target] + bj.fw[f] * if target == SPINE3 { 0.08 } else { 0.0 };
    // The second blow winds up only once the first has landed.
    let gap = if twice { 0.2 } else { 0.0 };
    for k in 0..1 + twice as usize {
        let o = j + gap * k as f64;
        sc.a.reach(arm, sc.env(0.3 + o, 0.38 + o, 0.4 + o, 0.46 + o), wind);
        sc.a.reach(arm, sc.env(0.4 + o, 0.48 + o, 0.52 + o, 0.66 + o), hit);
    }
    let twist = if arm == RIGHT { -0.3 } else { 0.3 };
    sc.a.pose(sc.env(0.38 + j, 0.48 + j, 0.52 + gap + j, 0.7 + gap + j), |s, w| {
        s.lean += 0.25 * w;
        s.twist += twist * w;
    });
    let cf = c as f64 + sc.react;
    if rng.chance(bend) {
        let own = 1 - arm;
        sc.b.reach(own, Env::bump(cf + 2.0, cf + 8.0, sc.t(0.85), sc.t(0.97)), |f| bj[f][shoulder(arm)] + bj.fw[f] * 0.06);
        sc.b.adjust(Env::bump(cf, cf + 5.0, cf + 15.0, cf + 35.0), |s, w| {
            s.crouch += 0.25 * w;
            s.lean += 0.3 * w;
            s.head_pitch += 0.3 * w;
        });
        sc.b.shift(Env::step(cf, cf + 12.0), sc.axis(c) * rng.range(0.12, 0.25));
    } else {
        let turn = if rng.chance(0.5) { 0.5 } else { -0.5 };
        sc.b.adjust(Env::bump(cf, cf + 3.0, cf + 6.0, cf + 24.0), |s, w| {
            s.head_yaw += turn * w;
            s.head_pitch -= 0.3 * w;
        });
        sc.recoil(c, rng.range(0.15, 0.35), 0.25);
    }
    Some(c)
}

/// The receiver's reaction to a blow on `leg` at contact `c` (kick, step on foot): doubles over,
/// steps back and, with probability `lift`, raises the hurt foot.
fn leg_blow(sc: &mut Scene, rng: &mut Rng, c: usize, leg: usize, lift: f64) {
    let bj = sc.b.snap();
    let cf = c as f64 + sc.react;
    if rng.chance(lift) {
        sc.b.step_to(leg, Env::bump(cf + 2.0, cf + 8.0, cf + 18.0, cf + 28.0), |f| bj[f][7 + leg] + UP * 0.25 - bj.fw[f] * 0.05);
    }
    let (double, crouch, hold) = (rng.range(0.2, 0.55), rng.range(0.0, 0.15), rng.range(12.0, 20.0));
    sc.b.adjust(Env::bump(cf, cf + 5.0, cf + hold, cf + hold + 15.0), |s, w| {
        s.lean += double * w;
        s.crouch += crouch * w;
        s.head_pitch += 0.3 * w;
    });
    sc.b.shift(Env::step(cf, cf + rng.range(10.0, 14.0)), sc.axis(c) * rng.range(0.12, 0.35));
}

/// The receiver turns the head (and a little the body) towards `side` after contact `c`, as
/// when touched from beside (pat on back, touch pocket, whisper).
fn glance(sc: &mut Scene, rng: &mut Rng, c: usize, side: f64) {
    let cf = c as f64 + sc.react;
    let (yaw, twist, roll) = (rng.range(0.15, 0.6), rng.range(0.0, 0.3), rng.range(0.0, 0.15));
    sc.b.adjust(Env::bump(cf + 2.0, cf + 8.0, sc.t(rng.range(0.8, 0.9)), sc.t(0.98)), |s, w| {
        s.head_yaw += yaw * side * w;
        s.twist += twist * side * w;
        s.head_roll += roll * side * w;
    });
}

/// What the receiver of a gesture aimed at them from afar (point, shoot, take a photo) does
/// from frame `c`: nothing, a guarding hand, clutching the chest, posing with a raised hand or
/// both hands up, drawn with the class's `odds` in that order.
fn aimed_at(sc: &mut Scene, rng: &mut Rng, c: usize, odds: [f64; 5]) {
    let bj = sc.b.snap();
    let hb = sc.b.hand();
    let cf = c as f64 + sc.react;
    let held = Env::bump(cf + 2.0, cf + 9.0, sc.t(rng.range(0.75, 0.9)), sc.t(0.98));
    let mut pick = rng.unit() * odds.iter().sum::<f64>();
    let choice = odds.iter().position(|&o| {
        pick -= o;
        pick < 0.0
    });
    match choice.unwrap_or(0) {
        1 => {
            sc.b.reach(hb, held, |f| bj[f][SPINE3] + bj.fw[f] * 0.25 + UP * 0.05);
            sc.b.adjust(held, |s, w| {
                s.lean -= 0.15 * w;
                s.head_pitch -= 0.15 * w;
            });
        }
        2 => {
            for arm in [LEFT, RIGHT] {
                sc.b.reach(arm, held, |f| bj[f][SPINE3] + bj.fw[f] * 0.12);
            }
            let (crouch, lean) = (rng.range(0.1, 0.3), rng.range(0.15, 0.4));
            sc.b.adjust(held, |s, w| {
                s.crouch += crouch * w;
                s.lean += lean * w;
            });
        }
        3 => {
            let lat = if hb == LEFT { 0.22 } else { -0.22 };
            sc.b.reach(hb, held, |f| bj[f][HEAD] + bj.lf[f] * lat + UP * 0.12 + bj.fw[f] * 0.05);
            sc.b.adjust(held, |s, w| s.head_roll += 0.15 * w);
        }
        4 => {
            for (arm, lat) in [(LEFT, 0.2), (RIGHT, -0.2)] {
                sc.b.reach(arm, held, |f| bj[f][HEAD] + bj.lf[f] * lat + bj.fw[f] * 0.15);
            }
            sc.b.adjust(held, |s, w| s.lean -= 0.1 * w);
        }
        _ => {}
    }
}

/// How far behind the shoulder a wind-up goes: less the higher the arm is raised.
pub(super) fn wind_back(high: f64) -> f64 {
    0.12 - 0.2 * high
}

/// The actor walks to the receiver's side (`side` > 0: the receiver's left), a little behind,
/// turned from the receiver's heading towards facing them by a share in `turn_lo..turn_hi`.
fn alongside(sc: &mut Scene, rng: &mut Rng, side: f64, j: f64, turn_lo: f64, turn_hi: f64) {
    let (lateral, back) = (rng.range(0.4, 0.55), rng.range(0.0, 0.15));
    let to = sc.b.ground(0) + sc.b.left(0) * (lateral * side * sc.b.style.scale) - sc.b.forward(0) * back;
    let own = sc.b.specs[0].heading;
    let facing = heading_of(-sc.b.left(0) * side);
    let heading = own + wrap(facing - own) * rng.range(turn_lo, turn_hi);
    sc.a.go_to(sc.t_walk(0.05), sc.t(0.35 + j), to, heading);
}

/// The two-handed shove of push and knock over: approach, both hands to the chest, lean in.
fn shove(sc: &mut Scene, rng: &mut Rng, j: f64) -> usize {
    sc.approach(0.05, 0.26 + j, rng.range(0.5, 0.62));
    let bj = sc.b.snap();
    let c = sc.frame(0.4 + j);
    let (axis, follow) = (sc.axis(c), Env::step(c as f64, c as f64 + 6.0));
    let drive = rng.range(0.05, 0.2);
    for (arm, side) in [(LEFT, -1.0), (RIGHT, 1.0)] {
        let chest = |f: usize| bj[f][SPINE3] + bj.fw[f] * 0.08 + bj.lf[f] * (0.08 * side);
        sc.a.reach(arm, sc.env(0.22 + j, 0.4 + j, 0.47 + j, 0.62 + j), |f| chest(f) + axis * drive * follow.at(f));
    }
    sc.a.pose(sc.env(0.28 + j, 0.4 + j, 0.48 + j, 0.64 + j), |s, w| s.lean += 0.28 * w);
    c
}

pub(super) fn shoulder(side: usize) -> usize {
    if side == LEFT {
        L_SHOULDER
    } else {
        R_SHOULDER
    }
}

pub(super) fn hip(side: usize) -> usize {
    if side == LEFT {
        L_HIP
    } else {
        R_HIP
    }
}

/// Generates one interaction of `class` between performers `styles` (actor first).
pub fn generate(class: usize, styles: [&Style; 2], rng: &mut Rng) -> Interaction {
    let info = &CLASSES[class];
    let (seconds, d_lo, d_hi) = layout(info.ntu_action);
    // Walking classes keep a walking pace: their tempo and the stretch of their actions vary less.
    let walking = matches!(info.ntu_action, 59 | 60 | 114 | 116 | 119);
    let tempo = 0.5 * (styles[0].speed + styles[1].speed) * if walking { rng.range(0.85, 1.1) } else { rng.range(0.78, 1.28) };
    let d = rng.range(d_lo, d_hi);
    // Walking in from beyond a metre gets its own time (at about 1.2 m/s).
    let walks_in = !matches!(info.ntu_action, 59 | 60 | 110 | 114 | 115 | 116);
    let pre = if walks_in { ((d - 1.0).max(0.0) / 1.2 * FPS).round() as usize } else { 0 };
    let action = ((seconds * FPS / tempo).round() as usize).clamp(40, 100 - pre);
    let frames = (action + pre).max(40) + 1;
    let center = DVec3::new(rng.range(-1.0, 1.0), 0.0, rng.range(-1.0, 1.0));
    let yaw = rng.range(0.0, 2.0 * PI);
    let axis = DVec3::new(yaw.sin(), 0.0, yaw.cos());
    let (ha, hb) = (yaw + rng.range(-0.4, 0.4), yaw + PI + rng.range(-0.4, 0.4));
    let mut a = Person::new(styles[0], frames, center - axis * d * 0.5, ha, rng);
    let mut b = Person::new(styles[1], frames, center + axis * d * 0.5, hb, rng);
    for p in [&mut a, &mut b] {
        p.vigour = rng.range(0.4, 1.3);
        // One performance in five uses the other hand.
        if rng.chance(0.2) {
            p.style.left_handed = !p.style.left_handed;
        }
        rest_arms(p, rng);
    }
    let onset = rng.range(0.0, if walking { 0.12 } else { 0.25 });
    let span = rng.range(if walking { 0.85 } else { 0.55 }, 1.03 - onset);
    let react = rng.range(0.0, 4.0);
    let effort = if rng.chance(0.3) { rng.range(0.25, 0.65) } else { 1.0 };
    a.reach_weight = effort;
    a.vigour *= effort;
    b.vigour *= effort;
    let mut sc = Scene { a, b, last: (frames - 1) as f64, pre: pre as f64, onset, span, react, effort };
    // Idle motion before the action's first contact and as it ends; the program's own moves
    // take over wherever they overlap.
    let (before, after) = (sc.t(0.25), sc.t(0.85));
    for p in [&mut sc.a, &mut sc.b] {
        fidget(p, 0.0, before, rng);
        fidget(p, after, sc.last, rng);
    }
    let contact = program(info.ntu_action, &mut sc, rng).filter(|_| effort == 1.0);
    sc.a.walk_cycle();
    sc.b.walk_cycle();
    Interaction { persons: [sc.a.all_joints(), sc.b.all_joints()], contact }
}

/// How `p` holds the arms while not using them: hanging, hands on the hips, folded in front,
/// held back, or one hand in a pocket. Reaches start from this pose and return to it.
pub(super) fn rest_arms(p: &mut Person, rng: &mut Rng) {
    let one = rng.below(2);
    let (swing, spread, bend, both) = match rng.below(6) {
        0 | 1 => return,
        2 => (-0.25, 0.55, 1.5, true),
        3 => (0.35, -0.15, 2.0, true),
        4 => (-0.35, 0.05, 0.3, true),
        _ => (0.05, 0.2, 0.5, false),
    };
    let held = Env::step(-2.0, -1.0);
    p.pose(held, |s, _| {
        for (k, arm) in s.arms.iter_mut().enumerate() {
            if both || k == one {
                arm.swing += swing;
                arm.spread = spread;
                arm.bend = bend;
            }
        }
    });
}

/// Up to three idle gestures of `p` between frames `from` and `to` (where there is room): looking
/// around, shifting the weight, touching the face, a hand on the hip, rubbing the hands.
fn fidget(p: &mut Person, from: f64, to: f64, rng: &mut Rng) {
    let mut start = from;
    for _ in 0..3 {
        let length = rng.range(10.0, 30.0);
        if to - start < length || rng.chance(0.15) {
            return;
        }
        let a = rng.range(start, to - length);
        let (b, c, d) = (a + 0.3 * length, a + 0.7 * length, a + length);
        let env = Env::bump(a, b, c, d);
        let arm = rng.below(2);
        let side = if arm == LEFT { 1.0 } else { -1.0 };
        let pj = p.snap();
        match rng.below(5) {
            0 => {
                let (yaw, pitch) = (rng.range(0.3, 0.8) * if rng.chance(0.5) { 1.0 } else { -1.0 }, rng.range(-0.2, 0.2));
                p.adjust(env, |s, w| {
                    s.head_yaw += yaw * w;
                    s.head_pitch += pitch * w;
                });
            }
            1 => {
                let (lean, twist) = (rng.range(-0.08, 0.08), rng.range(-0.25, 0.25));
                p.adjust(env, |s, w| {
                    s.side += lean * w;
                    s.twist += twist * w;
                });
            }
            2 => p.reach(arm, env, |f| pj[f][HEAD] + pj.fw[f] * 0.1 + pj.lf[f] * (0.05 * side) - UP * 0.08),
            3 => p.reach(arm, env, |f| pj[f][hip(arm)] + pj.lf[f] * (0.1 * side) + UP * 0.05),
            _ => {
                for arm in [LEFT, RIGHT] {
                    p.reach(arm, env, |f| pj[f][SPINE3] + pj.fw[f] * 0.25 - UP * 0.2);
                }
            }
        }
        start = d;
    }
}

/// Runs the class's program; returns the contact frame where there is one.
fn program(action: u32, sc: &mut Scene, rng: &mut Rng) -> Option<usize> {
    let ha = sc.a.hand();
    let hb = sc.b.hand();
    let j = rng.range(-0.04, 0.04);
    match action {
        // punch/slap: wind up behind the shoulder, strike the head (once or twice).
        50 => {
            let high = rng.range(0.0, 0.35);
            strike(sc, rng, ha, j, high, 0.25, 0.4)
        }
        // kick: raise the knee, kick the receiver's hips; the receiver doubles over and steps back.
        51 => {
            // Aimed from the thigh (0) past the knee (1) down the shin; a lower kick from closer.
            let (raise, low) = (rng.range(0.3, 0.6), rng.range(0.3, 1.2));
            sc.approach(0.05, 0.3 + j, rng.range(0.5, 0.68) - 0.25 * (low - 0.3));
            let bj = sc.b.snap();
            let aj = sc.a.snap();
            let c = sc.frame(0.47 + j);
            let knee = |f: usize| aj[f][hip(ha)] + aj.fw[f] * 0.35 - UP * raise;
            sc.a.step_to(ha, sc.env(0.3 + j, 0.38 + j, 0.4 + j, 0.45 + j), knee);
            let toward = -sc.axis(sc.frame(0.4));
            // The receiver's thigh on the kicking leg's side (facing each other, sides swap).
            let thigh = hip(1 - ha);
            let aim = |f: usize| bj[f][thigh].lerp(bj[f][4 + 1 - ha], low) + toward * 0.06;
            sc.a.step_to(ha, sc.env(0.4 + j, 0.47 + j, 0.5 + j, 0.62 + j), aim);
            let lean = rng.range(-0.05, 0.25);
            sc.a.adjust(sc.env(0.35 + j, 0.45 + j, 0.52 + j, 0.65 + j), |s, w| s.lean -= lean * w);
            leg_blow(sc, rng, c, 1 - ha, 0.3);
            Some(c)
        }
        // push: both hands on the chest; the receiver is driven back, sometimes hard.
        52 => {
            let c = shove(sc, rng, j);
            let hard = rng.chance(0.45);
            sc.recoil(c, rng.range(0.3, if hard { 0.75 } else { 0.55 }), if hard { 0.45 } else { 0.25 });
            if hard {
                let cf = c as f64 + sc.react;
                let tilt = rng.range(0.1, 0.7);
                sc.b.adjust(Env::bump(cf + 2.0, cf + 8.0, cf + 14.0, cf + 28.0), |s, w| {
                    s.crouch += 0.15 * w;
                    s.tilt -= tilt * w;
                });
            }
            Some(c)
        }
        // pat on back: come alongside, pat the upper back a few times; the receiver glances over.
        53 => {
            let side = if ha == RIGHT { 1.0 } else { -1.0 };
            alongside(sc, rng, side, j, 0.0, 0.7);
            let bj = sc.b.snap();
            let c = sc.frame(0.45 + j);
            let (rate, lift, down) = (rng.range(1.5, 3.0), rng.range(0.0, 0.08), rng.range(0.0, 0.3));
            let pat = |f: usize| {
                let beat = ((f as f64 - c as f64) / FPS * rate * 2.0 * PI).sin().max(0.0);
                bj[f][SPINE3] - bj.fw[f] * 0.13 + UP * (0.04 - down + lift * beat)
            };
            sc.a.reach(ha, sc.env(0.35 + j, 0.45 + j, rng.range(0.65, 0.82), 0.92), pat);
            glance(sc, rng, c, side);
            Some(c)
        }
        // point finger: the arm points straight at the receiver; the receiver shies away, or not.
        54 => {
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let reach = sc.a.body.offsets[18 + ha].length() + sc.a.body.offsets[20 + ha].length();
            let (low, extend) = (rng.range(0.0, 0.6), rng.range(0.8, 1.05));
            let point = |f: usize| {
                let s = aj[f][shoulder(ha)];
                s + (bj[f][HEAD].lerp(bj[f][SPINE3], low) - s).normalize_or(DVec3::Z) * reach * extend
            };
            sc.a.reach(ha, sc.env(0.2 + j, 0.35 + j, rng.range(0.6, 0.75), 0.88), point);
            let c = sc.frame(0.35 + j);
            aimed_at(sc, rng, c, [0.3, 0.45, 0.05, 0.1, 0.1]);
            Some(c)
        }
        // hugging: walk into each other's arms, hold, let go.
        55 => {
            sc.meet(0.05, 0.35 + j, rng.range(0.3, 0.38));
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let high = rng.below(2);
            for arm in [LEFT, RIGHT] {
                let lat = if arm == LEFT { -1.0 } else { 1.0 };
                let hgt = if arm == high { 0.05 } else { -0.2 };
                let around_b = |f: usize| bj[f][SPINE3] - bj.fw[f] * 0.1 + bj.lf[f] * (0.1 * lat) + UP * hgt;
                sc.a.reach(arm, sc.env(0.3 + j, 0.45 + j, 0.8, 0.93), around_b);
                let around_a = |f: usize| aj[f][SPINE3] - aj.fw[f] * 0.1 + aj.lf[f] * (0.1 * lat) + UP * (-0.15 - hgt);
                sc.b.reach(arm, sc.env(0.3 + j, 0.45 + j, 0.8, 0.93), around_a);
            }
            let e = sc.env(0.3 + j, 0.45 + j, 0.8, 0.93);
            sc.a.adjust(e, |s, w| s.lean += 0.15 * w);
            sc.b.adjust(e, |s, w| s.lean += 0.15 * w);
            None
        }
        // give something: the giver holds it out first, the taker reaches to the same point and
        // draws it in.
        56 => {
            sc.approach(0.05, 0.25, rng.range(0.6, 0.9));
            let m = sc.mid(sc.frame(0.3), rng.range(0.9, 1.2) * sc.a.style.scale);
            sc.a.reach(ha, sc.env(0.2 + j, 0.38 + j, 0.58 + j, 0.75 + j), |_| m);
            let bj = sc.b.snap();
            let c = sc.frame(0.5 + j);
            sc.b.reach(hb, sc.env(0.38 + j, 0.5 + j, 0.58 + j, 0.72 + j), |_| m);
            sc.b.reach(hb, sc.env(0.58 + j, 0.72 + j, 0.88, 0.98), |f| bj[f][SPINE3] + bj.fw[f] * 0.25 - UP * 0.1);
            Some(c)
        }
        // touch pocket: come alongside the receiver and reach for the hip pocket.
        57 => {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            alongside(sc, rng, side, j, 0.3, 1.0);
            let bj = sc.b.snap();
            let c = sc.frame(0.52 + j);
            let pocket_hip = if side > 0.0 { L_HIP } else { R_HIP };
            let up = rng.range(0.0, 0.3);
            let pocket = |f: usize| bj[f][pocket_hip] + bj.lf[f] * (0.08 * side) - bj.fw[f] * 0.04 + UP * up;
            sc.a.reach(ha, sc.env(0.4 + j, 0.52 + j, 0.7, 0.84), pocket);
            sc.a.adjust(sc.env(0.4 + j, 0.52 + j, 0.7, 0.84), |s, w| s.lean += 0.2 * w);
            glance(sc, rng, c, side);
            Some(c)
        }
        // shaking hands: right hands meet at the midpoint and pump up and down.
        58 => {
            sc.meet(0.05, 0.3, rng.range(0.6, 0.85));
            let base = sc.mid(sc.frame(0.35), rng.range(0.9, 1.1) * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let t0 = sc.t(0.45 + j);
            let (pump, rate) = (rng.range(0.0, 0.06), rng.range(1.8, 3.0));
            let shake = move |f: usize| base + UP * (pump * ((f as f64 - t0) / FPS * rate * 2.0 * PI).sin() * ((f as f64) > t0) as u8 as f64);
            let hold = rng.range(0.6, 0.8);
            let e = sc.env(0.28 + j, 0.45 + j, hold, hold + 0.15);
            sc.a.reach(RIGHT, e, shake);
            sc.b.reach(RIGHT, e, shake);
            Some(sc.frame(0.45 + j))
        }
        // walking towards each other, stopping about a metre apart.
        59 => {
            sc.meet(0.08, 0.85 + j, rng.range(0.9, 1.2));
            None
        }
        // walking apart: turn around and walk away from each other.
        60 => {
            let axis = sc.axis(0);
            let (ta, tb) = (PI + rng.range(-0.3, 0.3), PI + rng.range(-0.3, 0.3));
            let e = sc.step_env(0.05, 0.3 + j);
            sc.a.turn(e, ta);
            sc.b.turn(e, tb);
            let e = sc.step_env(0.25 + j, 0.95);
            sc.a.shift(e, -axis * rng.range(1.3, 2.0));
            sc.b.shift(e, axis * rng.range(1.3, 2.0));
            None
        }
        // hit with something: raise the arm high, swing down on the shoulder (once or twice).
        106 => {
            let high = rng.range(0.15, 0.45);
            strike(sc, rng, ha, j, high, 0.75, 0.6)
        }
        // wield knife: thrust at the belly three times; the receiver backs off, arms up.
        107 => {
            sc.approach(0.05, 0.22, rng.range(0.6, 0.8));
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            if rng.chance(0.6) {
                let ready = |f: usize| aj[f][SPINE3] + aj.fw[f] * 0.3 - UP * 0.1;
                sc.a.reach(ha, sc.env(0.12, 0.22, 0.88, 0.98), ready);
            }
            let thrusts = 1 + rng.below(4);
            // At the belly, up to the chest.
            let height = rng.range(0.0, 1.0);
            let every = 0.5 / thrusts as f64;
            for k in 0..thrusts {
                let o = every * k as f64 + j;
                sc.a.reach(ha, sc.env(0.25 + o, 0.31 + o, 0.33 + o, 0.4 + o), |f| bj[f][3].lerp(bj[f][SPINE3], height) + bj.fw[f] * 0.1);
            }
            let c = sc.frame(0.31 + j);
            let back = rng.range(0.1, 0.25);
            for k in 0..thrusts {
                let f0 = sc.t(0.31 + every * k as f64 + j) + sc.react;
                sc.b.shift(Env::step(f0, f0 + 8.0), sc.axis(c) * back);
            }
            // Backing off with the hands up, guarding, or hit.
            aimed_at(sc, rng, c, [0.1, 0.25, 0.3, 0.0, 0.35]);
            Some(c)
        }
        // knock over: the same two-handed shove; the receiver falls onto the back.
        108 => {
            let c = shove(sc, rng, j);
            let cf = c as f64 + sc.react;
            sc.b.shift(Env::step(cf, cf + 15.0), sc.axis(c) * rng.range(0.3, 0.6));
            let fall = rng.range(0.5, 1.45) * sc.effort;
            sc.b.pose(Env::step(cf + 2.0, cf + rng.range(18.0, 30.0)), |s, w| {
                s.tilt -= fall * w;
                s.crouch += 0.2 * w;
                s.arms[0].spread += 0.6 * w;
                s.arms[1].spread += 0.6 * w;
                s.head_pitch += 0.3 * w;
            });
            Some(c)
        }
        // grab stuff: the receiver holds something; the actor snatches it and pulls it in; the
        // receiver reaches after it.
        109 => {
            let height = rng.range(0.1, 0.35);
            let hold = |f: usize, bj: &Snap| bj[f][0] + bj.fw[f] * 0.35 + UP * height + bj.lf[f] * if hb == LEFT { 0.1 } else { -0.1 };
            sc.approach(0.05, 0.25, rng.range(0.6, 0.9));
            let bj = sc.b.snap();
            let held: Vec<DVec3> = (0..sc.b.len()).map(|f| hold(f, &bj)).collect();
            // Held from the start, or brought up as the actor comes.
            let shown = if rng.chance(0.5) { -1.0 } else { sc.t(rng.range(0.05, 0.2)) };
            sc.b.reach(hb, Env::bump(shown, shown + 8.0, sc.t(0.45 + j), sc.t(0.45 + j) + 6.0), |f| held[f]);
            let c = sc.frame(0.42 + j);
            sc.a.reach(ha, sc.env(0.28 + j, 0.42 + j, 0.46 + j, 0.6 + j), |f| held[f]);
            let aj = sc.a.snap();
            sc.a.reach(ha, sc.env(0.46 + j, 0.6 + j, 0.88, 0.98), |f| aj[f][SPINE3] + aj.fw[f] * 0.2);
            let cf = c as f64 + sc.react;
            sc.b.reach(hb, Env::bump(cf + 6.0, cf + 14.0, cf + 20.0, cf + 32.0), |f| aj[f][SPINE3] + aj.fw[f] * 0.3);
            sc.b.adjust(Env::bump(cf + 6.0, cf + 14.0, cf + 20.0, cf + 32.0), |s, w| s.lean += 0.2 * w);
            Some(c)
        }
        // shoot with gun: aim with one or both hands, one to three recoils; the receiver clutches
        // the chest.
        110 => {
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let reach = sc.a.body.offsets[18 + ha].length() + sc.a.body.offsets[20 + ha].length();
            let c = sc.frame(0.5 + j);
            let shots: Vec<f64> = (0..1 + rng.below(3)).map(|k| sc.t(0.5 + 0.12 * k as f64 + j)).collect();
            let high = rng.range(0.0, 0.6);
            let aim = |f: usize| {
                let s = aj[f][shoulder(ha)];
                let kick: f64 = shots.iter().map(|&t0| Env::bump(t0, t0 + 1.0, t0 + 1.0, t0 + 4.0).at(f)).sum();
                s + (bj[f][SPINE3].lerp(bj[f][HEAD], high) - s).normalize_or(DVec3::Z) * reach * 1.02 + UP * 0.08 * kick
            };
            sc.a.reach(ha, sc.env(0.18 + j, 0.34 + j, 0.82, 0.95), aim);
            if rng.chance(0.6) {
                sc.a.reach(1 - ha, sc.env(0.2 + j, 0.36 + j, 0.8, 0.94), |f| aim(f) - aj.fw[f] * 0.08 - UP * 0.04);
            }
            aimed_at(sc, rng, c, [0.1, 0.1, 0.55, 0.0, 0.25]);
            let cf = c as f64 + sc.react;
            sc.b.shift(Env::step(cf, cf + 10.0), sc.axis(c) * rng.range(0.0, 0.25));
            Some(c)
        }
        // step on foot: lift a foot and stamp on the receiver's; the receiver lifts it and hops.
        111 => {
            sc.approach(0.05, 0.25, rng.range(0.4, 0.65));
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let victim = if ha == RIGHT { LEFT } else { RIGHT };
            let toe = if victim == LEFT { L_FOOT } else { R_FOOT };
            let c = sc.frame(0.45 + j);
            // The knee comes up as for a kick, lower; the foot then stamps down.
            let raise = rng.range(0.45, 0.75);
            sc.a.step_to(ha, sc.env(0.3 + j, 0.38 + j, 0.4 + j, 0.45 + j), |f| aj[f][hip(ha)] + aj.fw[f] * 0.3 - UP * raise);
            sc.a.step_to(ha, sc.env(0.38 + j, 0.45 + j, 0.55 + j, 0.66 + j), |f| bj[f][toe] + UP * 0.07);
            let lean = rng.range(-0.05, 0.2);
            sc.a.adjust(sc.env(0.3 + j, 0.42 + j, 0.55 + j, 0.66 + j), |s, w| {
                s.crouch += 0.12 * w;
                s.lean += lean * w;
            });
            leg_blow(sc, rng, c, victim, 0.7);
            Some(c)
        }
        // high-five: dominant hands meet above the heads at the midpoint.
        112 => {
            sc.meet(0.05, 0.3, rng.range(0.7, 0.85));
            let m = sc.mid(sc.frame(0.35), rng.range(1.3, 1.8) * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let e = sc.env(0.25 + j, 0.45 + j, 0.5 + j, 0.68 + j);
            sc.a.reach(ha, e, |_| m);
            sc.b.reach(hb, e, |_| m);
            Some(sc.frame(0.45 + j))
        }
        // cheers and drink: glasses meet at the midpoint, then both drink.
        113 => {
            sc.meet(0.05, 0.25, rng.range(0.7, 0.85));
            let m = sc.mid(sc.frame(0.3), rng.range(1.05, 1.4) * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let e = sc.env(0.2 + j, 0.36 + j, 0.4 + j, 0.52 + j);
            sc.a.reach(ha, e, |_| m);
            sc.b.reach(hb, e, |_| m);
            let (drink, tilt) = (sc.env(0.45 + j, 0.6 + j, 0.8, 0.93), sc.env(0.55 + j, 0.65 + j, 0.8, 0.92));
            for (p, h) in [(&mut sc.a, ha), (&mut sc.b, hb)] {
                if rng.chance(0.7) {
                    let pj = p.snap();
                    p.reach(h, drink, |f| pj[f][HEAD] + pj.fw[f] * 0.12 - UP * 0.05);
                    p.adjust(tilt, |s, w| s.head_pitch -= 0.35 * w);
                }
            }
            Some(sc.frame(0.36 + j))
        }
        // carry something together: squat, lift it between them, walk sideways together.
        114 => {
            let axis = sc.axis(0);
            let side = axis.cross(UP).normalize() * if rng.chance(0.5) { 1.0 } else { -1.0 };
            let travel = side * rng.range(1.2, 2.0);
            let e = sc.step_env(0.35 + j, 0.92);
            sc.a.shift(e, travel);
            sc.b.shift(e, travel);
            let scale = 0.5 * (sc.a.style.scale + sc.b.style.scale);
            let lift = sc.step_env(0.15 + j, 0.3 + j);
            let perp = axis.cross(UP).normalize();
            let squat = sc.env(0.03, 0.15 + j, 0.18 + j, 0.3 + j);
            let centre: Vec<DVec3> = (0..sc.a.len()).map(|f| sc.mid(f, (0.35 + 0.55 * lift.at(f)) * scale)).collect();
            for (arm, lat) in [(LEFT, 1.0), (RIGHT, -1.0)] {
                let e = sc.env(0.03, 0.15 + j, 0.96, 1.1);
                sc.a.reach(arm, e, |f| centre[f] + perp * (0.2 * lat));
                sc.b.reach(arm, e, |f| centre[f] - perp * (0.2 * lat));
            }
            sc.a.adjust(squat, |s, w| s.crouch += 0.45 * w);
            sc.b.adjust(squat, |s, w| s.crouch += 0.45 * w);
            None
        }
        // take a photo: a camera held to the face, or a phone held out towards the receiver; the
        // receiver poses with a raised hand, or just stands.
        115 => {
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let e = sc.env(0.18 + j, 0.32 + j, rng.range(0.65, 0.8), 0.92);
            if rng.chance(0.55) {
                for (arm, lat) in [(LEFT, 0.07), (RIGHT, -0.07)] {
                    let cam = |f: usize| aj[f][HEAD] + aj.fw[f] * 0.22 + aj.lf[f] * lat - UP * 0.05;
                    sc.a.reach(arm, e, cam);
                }
                sc.a.adjust(sc.env(0.25 + j, 0.35 + j, 0.8, 0.9), |s, w| s.head_pitch += 0.1 * w);
            } else {
                let out = rng.range(0.4, 0.9);
                let phone = |f: usize| aj[f][HEAD] + (bj[f][HEAD] - aj[f][HEAD]).normalize_or(DVec3::Z) * out - UP * 0.12;
                sc.a.reach(ha, e, phone);
                if rng.chance(0.5) {
                    sc.a.reach(1 - ha, e, |f| phone(f) + aj.lf[f] * if ha == LEFT { -0.06 } else { 0.06 });
                }
            }
            aimed_at(sc, rng, sc.frame(0.28 + j), [0.35, 0.05, 0.0, 0.5, 0.1]);
            None
        }
        // follow: the receiver walks a bent path; the actor walks the same path behind.
        116 => {
            let axis = sc.axis(0);
            let gap = (sc.b.ground(0) - sc.a.ground(0)).length();
            let h = heading_of(axis);
            sc.a.specs.iter_mut().for_each(|s| s.heading = h);
            sc.b.specs.iter_mut().for_each(|s| s.heading = h);
            let bend = rng.range(-0.7, 0.7);
            let axis2 = DVec3::new((h + bend).sin(), 0.0, (h + bend).cos());
            let (l1, l2) = (rng.range(0.8, 1.4), rng.range(0.8, 1.4));
            let delay = rng.range(0.1, 0.16);
            sc.b.shift(sc.step_env(0.05, 0.5), axis * l1);
            sc.b.turn(sc.step_env(0.45, 0.55), bend);
            sc.b.shift(sc.step_env(0.5, 0.9), axis2 * l2);
            sc.a.shift(sc.step_env(0.05 + delay, 0.5 + delay), axis * (l1 + gap));
            sc.a.turn(sc.step_env(0.45 + delay + 0.04, 0.55 + delay + 0.04), bend);
            sc.a.shift(sc.step_env(0.5 + delay + 0.04, 0.96), axis2 * (l2 - 0.5 * gap).max(0.2));
            None
        }
        // whisper: step beside the receiver, lean to the ear, hand cupped at the mouth.
        117 => {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            alongside(sc, rng, side, j, 0.5, 1.0);
            let c = sc.frame(0.55 + j);
            sc.a.adjust(sc.env(0.4 + j, 0.52 + j, 0.8, 0.92), |s, w| {
                s.lean += 0.3 * w;
                s.head_pitch += 0.15 * w;
            });
            let aj = sc.a.snap();
            let lat = if ha == LEFT { 0.05 } else { -0.05 };
            sc.a.reach(ha, sc.env(0.45 + j, 0.55 + j, 0.8, 0.92), |f| aj[f][HEAD] + aj.fw[f] * 0.1 + aj.lf[f] * lat - UP * 0.04);
            glance(sc, rng, c, side);
            Some(c)
        }
        // exchange things: both hold something out at once, swap, and draw back.
        118 => {
            sc.meet(0.05, 0.28, rng.range(0.6, 0.9));
            let f = sc.frame(0.3);
            let m = sc.mid(f, rng.range(0.9, 1.2) * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let perp = sc.axis(f).cross(UP).normalize();
            let hold = rng.range(0.5, 0.68);
            let e = sc.env(0.25 + j, 0.4 + j, hold, hold + 0.15);
            sc.a.reach(ha, e, |_| m + perp * 0.06);
            sc.b.reach(hb, e, |_| m - perp * 0.06);
            let back = sc.env(hold + j, hold + 0.15 + j, 0.86, 0.97);
            for (p, h) in [(&mut sc.a, ha), (&mut sc.b, hb)] {
                let pj = p.snap();
                p.reach(h, back, |f| pj[f][SPINE3] + pj.fw[f] * 0.25 - UP * 0.1);
            }
            Some(sc.frame(0.4 + j))
        }
        // support somebody: the receiver is hunched and weak; the actor comes alongside, takes
        // them under the arm and they walk slowly together.
        119 => {
            sc.b.pose(Env::step(-1.0, 0.0), |s, _| {
                s.crouch += 0.15;
                s.lean += 0.3;
                s.head_pitch += 0.2;
            });
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let to = sc.b.ground(0) + sc.b.left(0) * (0.45 * side);
            sc.a.go_to(sc.t_walk(0.03), sc.t(0.3), to, sc.b.specs[0].heading);
            let walk = sc.b.forward(0) * rng.range(1.0, 1.6);
            let e = sc.step_env(0.38 + j, 0.97);
            sc.a.shift(e, walk);
            sc.b.shift(e, walk);
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            // The actor stands on the receiver's left when side > 0: near arms face each other.
            let (a_near, b_near) = if side > 0.0 { (RIGHT, LEFT) } else { (LEFT, RIGHT) };
            let far_shoulder = shoulder(1 - a_near);
            let far_hip = hip(1 - b_near);
            sc.b.reach(b_near, sc.env(0.3, 0.4, 0.98, 1.2), |f| aj[f][far_shoulder] + UP * 0.05);
            sc.a.reach(a_near, sc.env(0.28, 0.38, 0.98, 1.2), |f| bj[f][far_hip] + UP * 0.15 - bj.fw[f] * 0.08);
            Some(sc.frame(0.38))
        }
        // rock-paper-scissors: pump the fist three times, then throw a hand towards the middle.
        120 => {
            sc.meet(0.05, 0.22, rng.range(0.75, 0.9));
            let f = sc.frame(0.25);
            let m = sc.mid(f, 1.1 * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let t0 = sc.t(0.25 + j);
            let (pumping, throwing) = (sc.env(0.15, 0.25 + j, 0.58, 0.66), sc.env(0.58, 0.66, 0.85, 0.96));
            for (p, h) in [(&mut sc.a, ha), (&mut sc.b, hb)] {
                let pj = p.snap();
                let pump = |f: usize| {
                    let beat = ((f as f64 - t0) / FPS * 2.2 * 2.0 * PI).sin();
                    pj[f][SPINE3] + pj.fw[f] * 0.3 - UP * (0.05 + 0.08 * beat)
                };
                p.reach(h, pumping, pump);
                let throw = m - pj.fw[f] * 0.1;
                p.reach(h, throwing, |_| throw);
            }
            Some(sc.frame(0.66))
        }
        _ => None,
    }
}
