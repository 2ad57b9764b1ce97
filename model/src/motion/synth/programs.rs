//! The 26 interaction classes as motion programs. Person `a` is the actor of an asymmetric
//! class (or the first person of a symmetric one), `b` the receiver; the receiver's reactions
//! start at the contact frame, never before.

use std::f64::consts::PI;

use glam::DVec3;

use super::rng::Rng;
use super::script::{heading_of, Env, Person, Snap, Style, FPS, LEFT, RIGHT};
use crate::motion::classes::CLASSES;
use crate::motion::skeleton::{Pose, HEAD, L_FOOT, L_HIP, L_SHOULDER, R_FOOT, R_HIP, R_SHOULDER, SPINE3};

const UP: DVec3 = DVec3::Y;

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
        110 => (3.0, 1.4, 2.2),
        114 => (4.5, 0.9, 1.1),
        115 => (3.5, 1.5, 2.2),
        116 => (4.5, 1.0, 1.6),
        112 => (2.5, 0.8, 2.0),
        50 | 51 | 52 | 54 | 106 | 109 | 111 => (3.0, 0.8, 2.0),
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
}

impl Scene {
    /// Frame at fraction `x` of the action.
    fn t(&self, x: f64) -> f64 {
        self.pre + x * (self.last - self.pre)
    }

    /// Start frame of a walk that begins at fraction `x`: walks may use the extra frames.
    fn t_walk(&self, x: f64) -> f64 {
        x * (self.last - self.pre)
    }

    fn frame(&self, x: f64) -> usize {
        self.t(x).round() as usize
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
        let c = c as f64;
        let secs = |s: f64| s * FPS;
        self.b.shift(Env::step(c, c + secs(0.6)), axis * dist);
        self.b.adjust(Env::bump(c, c + secs(0.2), c + secs(0.4), c + secs(1.2)), |s, w| {
            s.lean -= lean * w;
            s.arms[0].spread += 0.4 * w;
            s.arms[1].spread += 0.4 * w;
        });
    }
}

fn shoulder(side: usize) -> usize {
    if side == LEFT {
        L_SHOULDER
    } else {
        R_SHOULDER
    }
}

fn hip(side: usize) -> usize {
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
    let tempo = 0.5 * (styles[0].speed + styles[1].speed) * rng.range(0.9, 1.1);
    let d = rng.range(d_lo, d_hi);
    // Walking in from beyond a metre gets its own time (at about 1.2 m/s).
    let walks_in = !matches!(info.ntu_action, 59 | 60 | 110 | 114 | 115 | 116);
    let pre = if walks_in { ((d - 1.0).max(0.0) / 1.2 * FPS).round() as usize } else { 0 };
    let action = ((seconds * FPS / tempo).round() as usize).clamp(40, 100 - pre);
    let frames = (action + pre).max(40) + 1;
    let center = DVec3::new(rng.range(-1.0, 1.0), 0.0, rng.range(-1.0, 1.0));
    let yaw = rng.range(0.0, 2.0 * PI);
    let axis = DVec3::new(yaw.sin(), 0.0, yaw.cos());
    let (ha, hb) = (yaw + rng.range(-0.25, 0.25), yaw + PI + rng.range(-0.25, 0.25));
    let a = Person::new(styles[0], frames, center - axis * d * 0.5, ha, rng);
    let b = Person::new(styles[1], frames, center + axis * d * 0.5, hb, rng);
    let mut sc = Scene { a, b, last: (frames - 1) as f64, pre: pre as f64 };
    let contact = program(info.ntu_action, &mut sc, rng);
    sc.a.walk_cycle();
    sc.b.walk_cycle();
    Interaction { persons: [sc.a.all_joints(), sc.b.all_joints()], contact }
}

/// Runs the class's program; returns the contact frame where there is one.
fn program(action: u32, sc: &mut Scene, rng: &mut Rng) -> Option<usize> {
    let ha = sc.a.hand();
    let hb = sc.b.hand();
    let j = rng.range(-0.04, 0.04);
    match action {
        // punch/slap: wind up, strike the head; the head and torso recoil, a step back.
        50 => {
            sc.approach(0.05, 0.3 + j, rng.range(0.45, 0.52));
            let bj = sc.b.snap();
            let aj = sc.a.snap();
            let c = sc.frame(0.48 + j);
            let back = |f: usize| aj[f][shoulder(ha)] - aj.fw[f] * 0.12 + UP * 0.05;
            sc.a.reach(ha, sc.env(0.3 + j, 0.38 + j, 0.4 + j, 0.46 + j), back);
            sc.a.reach(ha, sc.env(0.4 + j, 0.48 + j, 0.52 + j, 0.66 + j), |f| bj[f][HEAD]);
            sc.a.adjust(sc.env(0.38 + j, 0.48 + j, 0.52 + j, 0.7 + j), |s, w| {
                s.lean += 0.25 * w;
                s.twist += if ha == RIGHT { -0.3 } else { 0.3 } * w;
            });
            let turn = if rng.chance(0.5) { 0.5 } else { -0.5 };
            let cf = c as f64;
            sc.b.adjust(Env::bump(cf, cf + 3.0, cf + 6.0, cf + 24.0), |s, w| {
                s.head_yaw += turn * w;
                s.head_pitch -= 0.3 * w;
            });
            sc.recoil(c, rng.range(0.2, 0.35), 0.25);
            Some(c)
        }
        // kick: raise the knee, kick the receiver's hips; the receiver doubles over and steps back.
        51 => {
            sc.approach(0.05, 0.3 + j, rng.range(0.68, 0.76));
            let bj = sc.b.snap();
            let aj = sc.a.snap();
            let c = sc.frame(0.47 + j);
            let knee = |f: usize| aj[f][hip(ha)] + aj.fw[f] * 0.35 - UP * 0.45;
            sc.a.step_to(ha, sc.env(0.3 + j, 0.38 + j, 0.4 + j, 0.45 + j), knee);
            let toward = -sc.axis(sc.frame(0.4));
            // The receiver's thigh on the kicking leg's side (facing each other, sides swap).
            let thigh = hip(1 - ha);
            let aim = |f: usize| bj[f][thigh].lerp(bj[f][4 + 1 - ha], 0.3) + toward * 0.06;
            sc.a.step_to(ha, sc.env(0.4 + j, 0.47 + j, 0.5 + j, 0.62 + j), aim);
            sc.a.adjust(sc.env(0.35 + j, 0.45 + j, 0.52 + j, 0.65 + j), |s, w| s.lean -= 0.2 * w);
            let cf = c as f64;
            sc.b.adjust(Env::bump(cf, cf + 5.0, cf + 14.0, cf + 35.0), |s, w| {
                s.lean += 0.55 * w;
                s.crouch += 0.15 * w;
                s.head_pitch += 0.3 * w;
            });
            sc.b.shift(Env::step(cf, cf + 14.0), sc.axis(c) * rng.range(0.2, 0.35));
            Some(c)
        }
        // push: both hands on the chest; the receiver is driven back.
        52 => {
            sc.approach(0.05, 0.28 + j, rng.range(0.55, 0.65));
            let bj = sc.b.snap();
            let c = sc.frame(0.42 + j);
            let (axis, follow) = (sc.axis(c), Env::step(c as f64, c as f64 + 6.0));
            for (arm, side) in [(LEFT, -1.0), (RIGHT, 1.0)] {
                let chest = |f: usize| bj[f][SPINE3] + bj.fw[f] * 0.08 + bj.lf[f] * (0.08 * side);
                sc.a.reach(arm, sc.env(0.25 + j, 0.42 + j, 0.5 + j, 0.66 + j), |f| chest(f) + axis * 0.15 * follow.at(f));
            }
            sc.a.adjust(sc.env(0.3 + j, 0.42 + j, 0.5 + j, 0.66 + j), |s, w| s.lean += 0.25 * w);
            sc.recoil(c, rng.range(0.35, 0.6), 0.25);
            Some(c)
        }
        // pat on back: come alongside, pat the upper back a few times; the receiver glances over.
        53 => {
            let side = if ha == RIGHT { 1.0 } else { -1.0 };
            let to = sc.b.ground(0) + sc.b.left(0) * (0.45 * side * sc.b.style.scale) - sc.b.forward(0) * 0.05;
            sc.a.go_to(sc.t_walk(0.05), sc.t(0.35 + j), to, sc.b.specs[0].heading);
            let bj = sc.b.snap();
            let c = sc.frame(0.45 + j);
            let pat = |f: usize| {
                let beat = ((f as f64 - c as f64) / FPS * 2.5 * 2.0 * PI).sin().max(0.0);
                bj[f][SPINE3] - bj.fw[f] * 0.13 + UP * (0.04 + 0.06 * beat)
            };
            sc.a.reach(ha, sc.env(0.35 + j, 0.45 + j, 0.8, 0.92), pat);
            sc.b.adjust(sc.env(0.5 + j, 0.6 + j, 0.85, 0.98), |s, w| s.head_yaw += 0.35 * side * w);
            Some(c)
        }
        // point finger: the arm points straight at the receiver's face; the receiver shies away.
        54 => {
            let bj = sc.b.snap();
            let aj = sc.a.snap();
            let reach = sc.a.body.offsets[18 + ha].length() + sc.a.body.offsets[20 + ha].length();
            let point = |f: usize| {
                let s = aj[f][shoulder(ha)];
                s + (bj[f][HEAD] - s).normalize_or(DVec3::Z) * reach * 1.05
            };
            sc.a.reach(ha, sc.env(0.2 + j, 0.35 + j, 0.72, 0.88), point);
            let c = sc.frame(0.35 + j);
            let guard = |f: usize| bj[f][SPINE3] + bj.fw[f] * 0.25 + UP * 0.05;
            sc.b.reach(hb, Env::bump(c as f64 + 3.0, c as f64 + 10.0, sc.t(0.8), sc.t(0.95)), guard);
            sc.b.adjust(Env::bump(c as f64 + 2.0, c as f64 + 8.0, sc.t(0.8), sc.t(0.95)), |s, w| {
                s.lean -= 0.15 * w;
                s.head_pitch -= 0.15 * w;
            });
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
            sc.approach(0.05, 0.25, rng.range(0.75, 0.9));
            let m = sc.mid(sc.frame(0.3), 1.05 * sc.a.style.scale);
            sc.a.reach(ha, sc.env(0.2 + j, 0.38 + j, 0.58 + j, 0.75 + j), |_| m);
            let bj = sc.b.snap();
            let c = sc.frame(0.5 + j);
            sc.b.reach(hb, sc.env(0.38 + j, 0.5 + j, 0.58 + j, 0.72 + j), |_| m);
            sc.b.reach(hb, sc.env(0.58 + j, 0.72 + j, 0.88, 0.98), |f| bj[f][SPINE3] + bj.fw[f] * 0.25 - UP * 0.1);
            Some(c)
        }
        // touch pocket: sidle up to the receiver's side and reach for the hip pocket.
        57 => {
            let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
            let to = sc.b.ground(0) + sc.b.left(0) * (0.5 * side) - sc.b.forward(0) * 0.15;
            sc.a.go_to(sc.t_walk(0.05), sc.t(0.35 + j), to, heading_of(-sc.b.left(0) * side));
            let bj = sc.b.snap();
            let c = sc.frame(0.52 + j);
            let pocket_hip = if side > 0.0 { L_HIP } else { R_HIP };
            let pocket = |f: usize| bj[f][pocket_hip] + bj.lf[f] * (0.08 * side) - bj.fw[f] * 0.04;
            sc.a.reach(ha, sc.env(0.4 + j, 0.52 + j, 0.7, 0.84), pocket);
            sc.a.adjust(sc.env(0.4 + j, 0.52 + j, 0.7, 0.84), |s, w| s.lean += 0.2 * w);
            sc.b.adjust(Env::bump(c as f64 + 2.0, c as f64 + 8.0, sc.t(0.85), sc.t(0.98)), |s, w| {
                s.head_yaw += 0.5 * side * w;
                s.twist += 0.25 * side * w;
            });
            Some(c)
        }
        // shaking hands: right hands meet at the midpoint and pump up and down.
        58 => {
            sc.meet(0.05, 0.3, rng.range(0.62, 0.72));
            let base = sc.mid(sc.frame(0.35), 0.98 * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let t0 = sc.t(0.45 + j);
            let shake = move |f: usize| base + UP * (0.04 * ((f as f64 - t0) / FPS * 2.5 * 2.0 * PI).sin() * ((f as f64) > t0) as u8 as f64);
            let e = sc.env(0.28 + j, 0.45 + j, 0.75, 0.9);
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
        // hit with something: raise the arm high and swing down onto the receiver's shoulder.
        106 => {
            sc.approach(0.05, 0.25, rng.range(0.6, 0.72));
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let c = sc.frame(0.5 + j);
            let raise = |f: usize| aj[f][shoulder(ha)] + UP * 0.45 - aj.fw[f] * 0.05;
            sc.a.reach(ha, sc.env(0.2 + j, 0.36 + j, 0.42 + j, 0.48 + j), raise);
            let target_side = if ha == RIGHT { L_SHOULDER } else { R_SHOULDER };
            sc.a.reach(ha, sc.env(0.42 + j, 0.5 + j, 0.55 + j, 0.72 + j), |f| bj[f][target_side] + UP * 0.05);
            let cf = c as f64;
            let hit_side = if ha == RIGHT { RIGHT } else { LEFT };
            let own = 1 - hit_side;
            sc.b.reach(own, Env::bump(cf + 2.0, cf + 8.0, sc.t(0.85), sc.t(0.97)), |f| bj[f][shoulder(hit_side)] + bj.fw[f] * 0.06);
            sc.b.adjust(Env::bump(cf, cf + 5.0, cf + 15.0, cf + 35.0), |s, w| {
                s.crouch += 0.25 * w;
                s.lean += 0.3 * w;
                s.head_pitch += 0.3 * w;
            });
            sc.b.shift(Env::step(cf, cf + 12.0), sc.axis(c) * 0.15);
            Some(c)
        }
        // wield knife: thrust at the belly three times; the receiver backs off, arms up.
        107 => {
            sc.approach(0.05, 0.22, rng.range(0.7, 0.8));
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let ready = |f: usize| aj[f][SPINE3] + aj.fw[f] * 0.3 - UP * 0.1;
            sc.a.reach(ha, sc.env(0.12, 0.22, 0.88, 0.98), ready);
            for k in 0..3 {
                let o = 0.17 * k as f64 + j;
                sc.a.reach(ha, sc.env(0.25 + o, 0.31 + o, 0.33 + o, 0.4 + o), |f| bj[f][3] + bj.fw[f] * 0.1);
            }
            let c = sc.frame(0.31 + j);
            for k in 0..3 {
                let f0 = sc.t(0.31 + 0.17 * k as f64 + j);
                sc.b.shift(Env::step(f0, f0 + 8.0), sc.axis(c) * 0.2);
            }
            for arm in [LEFT, RIGHT] {
                let lat = if arm == LEFT { 0.12 } else { -0.12 };
                let guard = |f: usize| bj[f][SPINE3] + bj.fw[f] * 0.3 + bj.lf[f] * lat + UP * 0.1;
                sc.b.reach(arm, Env::bump(c as f64, c as f64 + 8.0, sc.t(0.88), sc.t(0.98)), guard);
            }
            sc.b.adjust(Env::bump(c as f64, c as f64 + 8.0, sc.t(0.88), sc.t(0.98)), |s, w| s.lean -= 0.15 * w);
            Some(c)
        }
        // knock over: a hard two-handed shove; the receiver falls onto the back.
        108 => {
            sc.approach(0.05, 0.22, rng.range(0.55, 0.62));
            let bj = sc.b.snap();
            let c = sc.frame(0.35 + j);
            for (arm, side) in [(LEFT, -1.0), (RIGHT, 1.0)] {
                let chest = |f: usize| bj[f][SPINE3] + bj.fw[f] * 0.08 + bj.lf[f] * (0.08 * side);
                sc.a.reach(arm, sc.env(0.2 + j, 0.35 + j, 0.42 + j, 0.56 + j), chest);
            }
            sc.a.adjust(sc.env(0.25 + j, 0.35 + j, 0.45 + j, 0.6 + j), |s, w| s.lean += 0.3 * w);
            let cf = c as f64;
            sc.b.shift(Env::step(cf, cf + 15.0), sc.axis(c) * rng.range(0.4, 0.6));
            sc.b.adjust(Env::step(cf + 2.0, cf + 24.0), |s, w| {
                s.tilt -= 1.45 * w;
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
            let hold = |f: usize, bj: &Snap| bj[f][0] + bj.fw[f] * 0.35 + UP * 0.2 + bj.lf[f] * if hb == LEFT { 0.1 } else { -0.1 };
            sc.approach(0.05, 0.25, rng.range(0.62, 0.72));
            let bj = sc.b.snap();
            let held: Vec<DVec3> = (0..sc.b.len()).map(|f| hold(f, &bj)).collect();
            sc.b.reach(hb, Env::bump(-1.0, 0.0, sc.t(0.45 + j), sc.t(0.45 + j) + 6.0), |f| held[f]);
            let c = sc.frame(0.42 + j);
            sc.a.reach(ha, sc.env(0.28 + j, 0.42 + j, 0.46 + j, 0.6 + j), |f| held[f]);
            let aj = sc.a.snap();
            sc.a.reach(ha, sc.env(0.46 + j, 0.6 + j, 0.88, 0.98), |f| aj[f][SPINE3] + aj.fw[f] * 0.2);
            let cf = c as f64;
            sc.b.reach(hb, Env::bump(cf + 6.0, cf + 14.0, cf + 20.0, cf + 32.0), |f| aj[f][SPINE3] + aj.fw[f] * 0.3);
            sc.b.adjust(Env::bump(cf + 6.0, cf + 14.0, cf + 20.0, cf + 32.0), |s, w| s.lean += 0.2 * w);
            Some(c)
        }
        // shoot with gun: aim with both hands, two recoils; the receiver clutches the chest.
        110 => {
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let reach = sc.a.body.offsets[18 + ha].length() + sc.a.body.offsets[20 + ha].length();
            let c = sc.frame(0.5 + j);
            let shots = [sc.t(0.5 + j), sc.t(0.64 + j)];
            let aim = |f: usize| {
                let s = aj[f][shoulder(ha)];
                let kick: f64 = shots.iter().map(|&t0| Env::bump(t0, t0 + 1.0, t0 + 1.0, t0 + 4.0).at(f)).sum();
                s + (bj[f][SPINE3] - s).normalize_or(DVec3::Z) * reach * 1.02 + UP * 0.08 * kick
            };
            sc.a.reach(ha, sc.env(0.18 + j, 0.34 + j, 0.82, 0.95), aim);
            sc.a.reach(1 - ha, sc.env(0.2 + j, 0.36 + j, 0.8, 0.94), |f| aim(f) - aj.fw[f] * 0.08 - UP * 0.04);
            let cf = c as f64;
            for arm in [LEFT, RIGHT] {
                sc.b.reach(arm, Env::bump(cf + 1.0, cf + 7.0, sc.t(0.9), sc.t(1.0)), |f| bj[f][SPINE3] + bj.fw[f] * 0.12);
            }
            sc.b.adjust(Env::bump(cf, cf + 6.0, sc.t(0.9), sc.t(1.0)), |s, w| {
                s.crouch += 0.3 * w;
                s.lean += 0.35 * w;
            });
            sc.b.shift(Env::step(cf, cf + 10.0), sc.axis(c) * 0.2);
            Some(c)
        }
        // step on foot: lift a foot and stamp on the receiver's; the receiver lifts it and hops.
        111 => {
            sc.approach(0.05, 0.25, rng.range(0.38, 0.45));
            let (aj, bj) = (sc.a.snap(), sc.b.snap());
            let victim = if ha == RIGHT { LEFT } else { RIGHT };
            let toe = if victim == LEFT { L_FOOT } else { R_FOOT };
            let c = sc.frame(0.45 + j);
            sc.a.step_to(ha, sc.env(0.3 + j, 0.38 + j, 0.4 + j, 0.45 + j), |f| aj[f][7 + ha] + UP * 0.2 + aj.fw[f] * 0.1);
            sc.a.step_to(ha, sc.env(0.38 + j, 0.45 + j, 0.55 + j, 0.66 + j), |f| bj[f][toe] + UP * 0.07);
            sc.a.adjust(sc.env(0.3 + j, 0.42 + j, 0.55 + j, 0.66 + j), |s, w| {
                s.crouch += 0.12 * w;
                s.lean += 0.15 * w;
            });
            let cf = c as f64;
            sc.b.step_to(victim, Env::bump(cf + 2.0, cf + 8.0, cf + 18.0, cf + 28.0), |f| bj[f][7 + victim] + UP * 0.25 - bj.fw[f] * 0.05);
            sc.b.adjust(Env::bump(cf, cf + 6.0, cf + 18.0, cf + 30.0), |s, w| {
                s.lean += 0.3 * w;
                s.head_pitch += 0.3 * w;
            });
            sc.b.shift(Env::step(cf + 2.0, cf + 12.0), sc.axis(c) * 0.15);
            Some(c)
        }
        // high-five: dominant hands meet above the heads at the midpoint.
        112 => {
            sc.meet(0.05, 0.3, rng.range(0.7, 0.85));
            let m = sc.mid(sc.frame(0.35), 1.72 * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let e = sc.env(0.25 + j, 0.45 + j, 0.5 + j, 0.68 + j);
            sc.a.reach(ha, e, |_| m);
            sc.b.reach(hb, e, |_| m);
            Some(sc.frame(0.45 + j))
        }
        // cheers and drink: glasses meet at the midpoint, then both drink.
        113 => {
            sc.meet(0.05, 0.25, rng.range(0.7, 0.85));
            let m = sc.mid(sc.frame(0.3), 1.25 * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let e = sc.env(0.2 + j, 0.36 + j, 0.4 + j, 0.52 + j);
            sc.a.reach(ha, e, |_| m);
            sc.b.reach(hb, e, |_| m);
            let (drink, tilt) = (sc.env(0.45 + j, 0.6 + j, 0.8, 0.93), sc.env(0.55 + j, 0.65 + j, 0.8, 0.92));
            for (p, h) in [(&mut sc.a, ha), (&mut sc.b, hb)] {
                let pj = p.snap();
                p.reach(h, drink, |f| pj[f][HEAD] + pj.fw[f] * 0.12 - UP * 0.05);
                p.adjust(tilt, |s, w| s.head_pitch -= 0.35 * w);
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
        // take a photo: hold a camera to the face; the receiver poses with a raised hand.
        115 => {
            let aj = sc.a.snap();
            for (arm, lat) in [(LEFT, 0.07), (RIGHT, -0.07)] {
                let cam = |f: usize| aj[f][HEAD] + aj.fw[f] * 0.22 + aj.lf[f] * lat - UP * 0.05;
                sc.a.reach(arm, sc.env(0.18 + j, 0.32 + j, 0.8, 0.92), cam);
            }
            sc.a.adjust(sc.env(0.25 + j, 0.35 + j, 0.8, 0.9), |s, w| s.head_pitch += 0.1 * w);
            let bj = sc.b.snap();
            let lat = if hb == LEFT { 0.22 } else { -0.22 };
            let pose = |f: usize| bj[f][HEAD] + bj.lf[f] * lat + UP * 0.12 + bj.fw[f] * 0.05;
            sc.b.reach(hb, sc.env(0.28 + j, 0.42 + j, 0.75, 0.9), pose);
            sc.b.adjust(sc.env(0.3 + j, 0.42 + j, 0.75, 0.9), |s, w| s.head_roll += 0.15 * w);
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
            let to = sc.b.ground(0) + sc.b.left(0) * (0.42 * side);
            sc.a.go_to(sc.t_walk(0.05), sc.t(0.38), to, heading_of(-sc.b.left(0) * side));
            let c = sc.frame(0.55 + j);
            sc.a.adjust(sc.env(0.4 + j, 0.52 + j, 0.8, 0.92), |s, w| {
                s.lean += 0.3 * w;
                s.head_pitch += 0.15 * w;
            });
            let aj = sc.a.snap();
            let lat = if ha == LEFT { 0.05 } else { -0.05 };
            sc.a.reach(ha, sc.env(0.45 + j, 0.55 + j, 0.8, 0.92), |f| aj[f][HEAD] + aj.fw[f] * 0.1 + aj.lf[f] * lat - UP * 0.04);
            sc.b.adjust(Env::bump(c as f64, c as f64 + 8.0, sc.t(0.82), sc.t(0.95)), |s, w| {
                s.head_roll += 0.15 * side * w;
                s.head_yaw += 0.25 * side * w;
            });
            Some(c)
        }
        // exchange things: both hold something out at once, swap, and draw back.
        118 => {
            sc.meet(0.05, 0.28, rng.range(0.7, 0.85));
            let f = sc.frame(0.3);
            let m = sc.mid(f, 1.05 * 0.5 * (sc.a.style.scale + sc.b.style.scale));
            let perp = sc.axis(f).cross(UP).normalize();
            let e = sc.env(0.25 + j, 0.4 + j, 0.55, 0.7);
            sc.a.reach(ha, e, |_| m + perp * 0.06);
            sc.b.reach(hb, e, |_| m - perp * 0.06);
            let back = sc.env(0.55 + j, 0.7 + j, 0.86, 0.97);
            for (p, h) in [(&mut sc.a, ha), (&mut sc.b, hb)] {
                let pj = p.snap();
                p.reach(h, back, |f| pj[f][SPINE3] + pj.fw[f] * 0.25 - UP * 0.1);
            }
            Some(sc.frame(0.4 + j))
        }
        // support somebody: the receiver is hunched and weak; the actor comes alongside, takes
        // them under the arm and they walk slowly together.
        119 => {
            sc.b.adjust(Env::step(-1.0, 0.0), |s, _| {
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
