//! Timeline editing for synthetic persons: performers' styles, envelopes, and operations that
//! add root motion, turns, reaches and posture changes over frame ranges.

use glam::DVec3;

use super::body::{self, Body, PoseSpec};
use super::rng::Rng;
use crate::motion::skeleton::Pose;

pub const FPS: f64 = 20.0;

/// A performer's fixed style: body size, tempo and mannerisms.
#[derive(Clone, Debug)]
pub struct Style {
    pub scale: f64,
    pub arm_ratio: f64,
    /// Tempo factor (> 1: faster).
    pub speed: f64,
    pub arm_swing: f64,
    /// Habitual forward lean (radians).
    pub posture: f64,
    /// Amplitude of the slow random sway (radians).
    pub sway: f64,
    pub left_handed: bool,
}

impl Style {
    pub fn performer(seed: u64, id: usize) -> Self {
        let mut r = Rng::derive(seed, 1, id as u64);
        Self {
            scale: r.range(0.87, 1.12),
            arm_ratio: r.range(0.94, 1.06),
            speed: r.range(0.8, 1.2),
            arm_swing: r.range(0.4, 1.3),
            posture: r.range(-0.06, 0.15),
            sway: r.range(0.01, 0.045),
            left_handed: r.chance(0.3),
        }
    }
}

/// A weight over frames: 0 before `a`, rising smoothly to 1 at `b`, 1 until `c`, falling to 0 at
/// `d`. Use `f64::INFINITY` for `c` and `d` to hold.
#[derive(Clone, Copy, Debug)]
pub struct Env {
    pub a: f64,
    pub b: f64,
    pub c: f64,
    pub d: f64,
}

fn smooth(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

impl Env {
    pub fn bump(a: f64, b: f64, c: f64, d: f64) -> Self {
        Self { a, b, c, d }
    }

    /// Rise from `a` to `b`, then hold.
    pub fn step(a: f64, b: f64) -> Self {
        Self { a, b, c: f64::INFINITY, d: f64::INFINITY }
    }

    pub fn at(&self, f: usize) -> f64 {
        let f = f as f64;
        let rise = if self.b > self.a { smooth((f - self.a) / (self.b - self.a)) } else { (f >= self.a) as u8 as f64 };
        let fall = if self.d > self.c { 1.0 - smooth((f - self.c) / (self.d - self.c)) } else { (f < self.c) as u8 as f64 };
        rise.min(fall)
    }
}

pub const LEFT: usize = 0;
pub const RIGHT: usize = 1;

pub struct Snap {
    pub joints: Vec<Pose>,
    pub fw: Vec<DVec3>,
    pub lf: Vec<DVec3>,
}

impl std::ops::Index<usize> for Snap {
    type Output = Pose;
    fn index(&self, f: usize) -> &Pose {
        &self.joints[f]
    }
}

pub struct Person {
    pub body: Body,
    pub style: Style,
    pub specs: Vec<PoseSpec>,
    /// How strongly this performance's expressive changes ([`Person::adjust`]) are made.
    pub vigour: f64,
    /// How far this performance's reaches go towards their targets (1: all the way).
    pub reach_weight: f64,
}

impl Person {
    /// A person standing at `pos` facing `heading`, with the performer's slow sway.
    pub fn new(style: &Style, frames: usize, pos: DVec3, heading: f64, rng: &mut Rng) -> Self {
        let mut base = PoseSpec { x: pos.x, z: pos.z, heading, lean: style.posture, ..Default::default() };
        for arm in base.arms.iter_mut() {
            arm.spread = 0.12;
            arm.bend = 0.2;
        }
        // Each channel sways as a sum of two slow sines with random phases, some days more.
        let sway = style.sway * rng.range(0.5, 2.5);
        let mut waves = [[0.0f64; 4]; 7];
        for w in waves.iter_mut() {
            *w = [rng.range(0.15, 0.6), rng.range(0.0, 6.3), rng.range(0.4, 1.1), rng.range(0.0, 6.3)];
        }
        let specs = (0..frames)
            .map(|f| {
                let t = f as f64 / FPS;
                let s = |k: usize| {
                    let w = waves[k];
                    sway * ((w[0] * std::f64::consts::TAU * t + w[1]).sin() + 0.5 * (w[2] * std::f64::consts::TAU * t + w[3]).sin())
                };
                let mut p = base;
                p.lean += s(0);
                p.side += s(1);
                p.twist += s(2);
                p.head_pitch += s(3);
                p.head_yaw += 2.0 * s(4);
                p.arms[0].swing += 2.0 * s(5);
                p.arms[1].swing += 2.0 * s(6);
                p
            })
            .collect();
        Self { body: Body::new(style.scale, style.arm_ratio), style: style.clone(), specs, vigour: 1.0, reach_weight: 1.0 }
    }

    pub fn len(&self) -> usize {
        self.specs.len()
    }

    /// Index of the dominant arm (and leg).
    pub fn hand(&self) -> usize {
        if self.style.left_handed {
            LEFT
        } else {
            RIGHT
        }
    }

    pub fn joints(&self, f: usize) -> Pose {
        body::pose(&self.body, &self.specs[f])
    }

    pub fn all_joints(&self) -> Vec<Pose> {
        (0..self.len()).map(|f| self.joints(f)).collect()
    }

    /// A frozen copy of the joints and directions, for targets that follow this person while
    /// the person itself is being edited.
    pub fn snap(&self) -> Snap {
        Snap {
            joints: self.all_joints(),
            fw: self.specs.iter().map(|s| s.forward()).collect(),
            lf: self.specs.iter().map(|s| s.left()).collect(),
        }
    }

    pub fn ground(&self, f: usize) -> DVec3 {
        self.specs[f].ground()
    }

    pub fn forward(&self, f: usize) -> DVec3 {
        self.specs[f].forward()
    }

    pub fn left(&self, f: usize) -> DVec3 {
        self.specs[f].left()
    }

    /// Moves the root by `delta`, weighted over time by `env`.
    pub fn shift(&mut self, env: Env, delta: DVec3) {
        for (f, s) in self.specs.iter_mut().enumerate() {
            let w = env.at(f);
            s.x += delta.x * w;
            s.z += delta.z * w;
        }
    }

    pub fn turn(&mut self, env: Env, angle: f64) {
        for (f, s) in self.specs.iter_mut().enumerate() {
            s.heading += angle * env.at(f);
        }
    }

    /// Walks (or steps) to `to` and turns to face `heading` between frames `a` and `b`.
    pub fn go_to(&mut self, a: f64, b: f64, to: DVec3, heading: f64) {
        let f = (a.max(0.0) as usize).min(self.len() - 1);
        let delta = to - self.ground(f);
        let turn = wrap(heading - self.specs[f].heading);
        self.shift(Env::step(a, b), delta);
        self.turn(Env::step(a, b), turn);
    }

    /// Moves the wrist of `arm` towards `target(frame)` with weight `env`, blending with any
    /// reach already set so that successive reaches chain smoothly.
    pub fn reach(&mut self, arm: usize, env: Env, target: impl Fn(usize) -> DVec3) {
        for f in 0..self.len() {
            let w = env.at(f) * self.reach_weight;
            if w > 0.0 {
                blend(&mut self.specs[f].arms[arm], w, target(f));
            }
        }
    }

    /// The same as [`Person::reach`] for the ankle of `leg`.
    pub fn step_to(&mut self, leg: usize, env: Env, target: impl Fn(usize) -> DVec3) {
        for f in 0..self.len() {
            let w = env.at(f) * self.reach_weight;
            if w > 0.0 {
                blend(&mut self.specs[f].legs[leg], w, target(f));
            }
        }
    }

    /// Applies `change(spec, weight)` with the weight of `env` times the performance's vigour on
    /// every frame where it is > 0: a gesture made more or less strongly.
    pub fn adjust(&mut self, env: Env, change: impl Fn(&mut PoseSpec, f64)) {
        let vigour = self.vigour;
        self.pose(env, |s, w| change(s, w * vigour));
    }

    /// The same as [`Person::adjust`] at full weight, for changes that must happen in full
    /// whatever the performance's vigour (a fall, a hunched receiver, the lean that carries a
    /// blow to its target).
    pub fn pose(&mut self, env: Env, change: impl Fn(&mut PoseSpec, f64)) {
        for (f, s) in self.specs.iter_mut().enumerate() {
            let w = env.at(f);
            if w > 0.0 {
                change(s, w);
            }
        }
    }

    /// Derives the leg cycle and arm swing from the root's motion; call once the path is final.
    pub fn walk_cycle(&mut self) {
        self.gait_cycle(1.3 * self.style.scale);
    }

    /// [`Person::walk_cycle`] with `stride` metres of travel per leg cycle (longer when running).
    pub fn gait_cycle(&mut self, stride: f64) {
        let n = self.len();
        let mut speed = vec![0.0; n];
        let mut dir = vec![0.0; n];
        let mut phase = 0.0;
        let mut last_dir = 0.0;
        for f in 0..n {
            let (a, b) = (f.saturating_sub(1), f);
            let d = self.specs[b].ground() - self.specs[a].ground();
            let h = self.specs[f].heading;
            let local = DVec3::new(d.x * h.cos() - d.z * h.sin(), 0.0, d.x * h.sin() + d.z * h.cos());
            speed[f] = d.length() * FPS;
            if speed[f] > 0.05 {
                last_dir = local.x.atan2(local.z);
            }
            dir[f] = last_dir;
        }
        for f in 0..n {
            // A trailing average: legs never start moving before the root does.
            let lo = f.saturating_sub(4);
            let hi = f + 1;
            let avg = speed[lo..hi].iter().sum::<f64>() / (hi - lo) as f64;
            let s = &mut self.specs[f];
            s.gait_amp = (avg / 1.0).min(1.0);
            s.gait_dir = dir[f];
            s.gait_phase = phase;
            let swing = 0.35 * self.style.arm_swing * s.gait_amp * phase.sin();
            s.arms[0].swing -= swing;
            s.arms[1].swing += swing;
            phase += std::f64::consts::TAU * speed[f] / FPS / stride;
        }
    }
}

fn blend(limb: &mut body::Limb, w: f64, target: DVec3) {
    let r0 = limb.reach;
    let r = r0 * (1.0 - w) + w;
    limb.target = (limb.target * r0 * (1.0 - w) + target * w) / r;
    limb.reach = r;
}

/// Angle wrapped to (-pi, pi].
pub fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut x = a % t;
    if x > std::f64::consts::PI {
        x -= t;
    } else if x <= -std::f64::consts::PI {
        x += t;
    }
    x
}

/// Heading angle that faces along `dir` (horizontal).
pub fn heading_of(dir: DVec3) -> f64 {
    dir.x.atan2(dir.z)
}
