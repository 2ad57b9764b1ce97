//! The synthetic single-person set that pretrains the denoiser, as HumanML3D does in the paper:
//! one person's motion programs on the 22-joint skeleton, general movements and the movements
//! the interactions are made of, each with several English phrasings that name nobody else, so
//! that pretraining teaches words to movement and not the interaction set's sentences.
//!
//! Performers 40-69 make the train split, 70-74 val and 75-79 test: none of them performs in
//! the interaction set (ids 0-39), whose val and test performers (30-39) stay unseen.

use std::f64::consts::PI;
use std::ops::Range;
use std::path::Path;

use anyhow::{bail, Result};
use glam::DVec3;
use sha2::{Digest, Sha256};

use super::body::PoseSpec;
use super::programs::{hip, rest_arms, shoulder, wind_back, UP};
use super::rng::Rng;
use super::script::{Env, Person, Style, FPS, LEFT, RIGHT};
use super::{progress_bar, write_sample_folder, SynthConfig};
use crate::motion::dataset::{self, ClassEntry, Manifest, SampleEntry, SoloArrays, SPLITS};
use crate::motion::skeleton::{self, Pose, HEAD, SPINE3};
use Side::{Either, Named};

/// Performer ids of each split: 40-69 / 70-74 / 75-79.
pub fn solo_split_performers(split: usize) -> Range<usize> {
    match split {
        0 => 40..70,
        1 => 70..75,
        _ => 75..80,
    }
}

/// Which arm or leg a program uses.
#[derive(Clone, Copy)]
enum Side {
    /// The one its phrasings name.
    Named(usize),
    /// Its phrasings name none: the performer's dominant side (the other in one take in five).
    Either,
}

pub struct SoloProgram {
    pub name: &'static str,
    /// Descriptions that fit every performance of the program; a sample draws one.
    pub phrasings: &'static [&'static str],
    side: Side,
    /// Nominal duration (seconds) at tempo 1.
    seconds: f64,
    perform: fn(&mut Act, &mut Rng),
}

const fn program(name: &'static str, seconds: f64, side: Side, perform: fn(&mut Act, &mut Rng), phrasings: &'static [&'static str]) -> SoloProgram {
    SoloProgram { name, phrasings, side, seconds, perform }
}

pub const SOLO_PROGRAMS: [SoloProgram; 42] = [
    program("walk forward", 3.5, Either, walk_forward, &["a person walks forward", "a person walks straight ahead", "a person takes several steps forward"]),
    program("walk in a circle", 5.0, Either, walk_circle, &["a person walks in a circle", "a person walks around in a circle", "a person walks along a circular path"]),
    program("run", 3.0, Either, run, &["a person runs forward", "a person jogs straight ahead", "a person runs ahead quickly"]),
    program("turn around", 3.0, Either, turn_around, &["a person turns around", "a person turns around on the spot", "a person turns to face the opposite direction"]),
    program("jump in place", 3.0, Either, jump_in_place, &["a person jumps in place", "a person jumps up and down on the spot", "a person hops up with both feet"]),
    program("jump forward", 3.0, Either, jump_forward, &["a person jumps forward", "a person leaps forward with both feet", "a person does a standing jump forward"]),
    program("crouch", 3.0, Either, crouch, &["a person crouches down", "a person bends the knees and crouches low", "a person crouches down and stays low"]),
    program("squat and stand up", 4.0, Either, squat_and_stand, &["a person squats down low and stands back up", "a person sits down into a deep squat and stands up again", "a person sits down low, then rises to standing"]),
    program("wave", 3.0, Either, wave, &["a person waves hello", "a person raises a hand and waves", "a person waves one hand in greeting"]),
    program("wave right hand", 3.0, Named(RIGHT), wave, &["a person waves the right hand", "a person waves with the right hand", "a person lifts the right hand and waves"]),
    program("wave left hand", 3.0, Named(LEFT), wave, &["a person waves the left hand", "a person waves with the left hand", "a person lifts the left hand and waves"]),
    program("raise right hand", 3.0, Named(RIGHT), raise_one, &["a person raises the right hand", "a person lifts the right arm above the head", "a person puts the right hand up in the air"]),
    program("raise left hand", 3.0, Named(LEFT), raise_one, &["a person raises the left hand", "a person lifts the left arm above the head", "a person puts the left hand up in the air"]),
    program("raise both hands", 3.0, Either, raise_both, &["a person raises both hands", "a person lifts both arms above the head", "a person puts both hands up in the air"]),
    program("bend forward", 4.0, Either, bend_forward, &["a person bends forward and straightens up again", "a person bends down at the waist and comes back up", "a person leans far forward, then stands up straight"]),
    program("look around", 4.0, Either, look_around, &["a person looks around", "a person looks to the left and to the right", "a person turns the head to look around"]),
    program("sidestep left", 3.5, Named(LEFT), sidestep, &["a person walks sideways to the left", "a person side-steps to the left", "a person shuffles sideways to the left"]),
    program("sidestep right", 3.5, Named(RIGHT), sidestep, &["a person walks sideways to the right", "a person side-steps to the right", "a person shuffles sideways to the right"]),
    program("thrust right arm", 2.5, Named(RIGHT), thrust, &["a person thrusts the right arm forward", "a person jabs forward with the right fist", "a person throws a punch into the air with the right hand"]),
    program("thrust left arm", 2.5, Named(LEFT), thrust, &["a person thrusts the left arm forward", "a person jabs forward with the left fist", "a person throws a punch into the air with the left hand"]),
    program("overhead swing", 3.0, Either, overhead_swing, &["a person raises one arm high and swings it down hard", "a person brings an arm down from above the head in a chopping motion", "a person swings one arm down from overhead"]),
    program("stagger back", 3.0, Either, stagger_back, &["a person staggers backwards", "a person stumbles back a few steps", "a person loses balance and staggers backwards"]),
    program("recoil holding the head", 3.0, Either, recoil_holding_head, &["a person recoils and holds the head", "a person flinches back and puts a hand to the head", "a person reels back clutching the head"]),
    program("double over", 3.0, Either, double_over, &["a person doubles over holding the stomach", "a person hunches forward clutching the belly with both hands", "a person bends over in pain, holding the stomach"]),
    program("reach and grasp", 3.0, Either, reach_and_grasp, &["a person reaches out and closes the hand", "a person reaches forward, grasps at something and pulls the hand back", "a person stretches out a hand, grabs hold and draws it in"]),
    program("hold out a hand", 3.0, Either, hold_out, &["a person holds one hand out in front", "a person extends a hand forward as if offering something", "a person stretches an arm out in front and keeps it still"]),
    program("stamp", 2.5, Either, stamp, &["a person lifts the foot and stamps down", "a person raises one knee and stamps the foot on the ground", "a person stomps one foot hard on the floor"]),
    program("kick forward", 2.5, Either, kick, &["a person kicks forward", "a person does a front kick", "a person raises a knee and kicks out in front"]),
    program("step and push", 3.0, Either, step_and_push, &["a person steps forward and pushes out with both hands", "a person steps forward with both hands pushing", "a person lunges forward, thrusting both palms out"]),
    program("step back", 3.0, Either, step_back, &["a person steps back", "a person takes a few steps backwards", "a person backs away"]),
    program("bow", 3.0, Either, bow, &["a person bows", "a person bows politely", "a person bends at the waist in a bow"]),
    program("point", 3.0, Either, point, &["a person raises an arm to point ahead", "a person points into the distance", "a person extends one arm and points forward"]),
    program("photo pose", 3.5, Either, photo, &["a person holds both hands up in front of the face as if taking a photo", "a person raises a camera to the eyes with both hands", "a person holds up a camera and looks through it"]),
    program("aim", 3.0, Either, aim, &["a person holds both arms straight out in front and aims", "a person aims forward with both hands clasped", "a person stretches out both arms and aims straight ahead"]),
    program("shield the face", 3.0, Either, shield, &["a person shields the face with both arms", "a person covers the face with both forearms", "a person raises both arms in front of the face for protection"]),
    program("clutch the chest", 3.0, Either, clutch_chest, &["a person clutches the chest with both hands", "a person grabs at the chest and hunches over", "a person presses both hands to the chest and sags"]),
    program("fall backwards", 3.0, Either, fall_back, &["a person falls over backwards", "a person topples backwards onto the floor", "a person loses balance and falls on the back"]),
    program("drink", 4.0, Either, drink, &["a person raises a cup to the mouth and drinks", "a person drinks from a glass", "a person takes a sip from a cup held in one hand"]),
    program("fist pump", 4.0, Either, fist_pump, &["a person pumps a fist up and down three times and then throws the hand forward", "a person shakes a fist three times, then thrusts the hand out in front"]),
    program("open and wrap the arms", 3.5, Either, open_and_wrap, &["a person opens the arms wide, then wraps both arms in front of the chest", "a person spreads both arms wide, then closes the arms as if in an embrace"]),
    program("pick up", 4.0, Either, pick_up, &["a person bends down, picks something up from the floor and stands up", "a person squats and lifts something off the ground with both hands", "a person picks up a box from the floor with both hands"]),
    program("glance back", 3.0, Either, glance_back, &["a person looks back over one shoulder", "a person glances over the shoulder", "a person turns the head and upper body to look behind"]),
];

/// Spine1, the belly.
const BELLY: usize = 3;

fn knee(leg: usize) -> usize {
    4 + leg
}

fn ankle(leg: usize) -> usize {
    7 + leg
}

/// +1 for the left limb, -1 for the right: times the person's left, the limb's outward side.
fn outward(side: usize) -> f64 {
    if side == LEFT {
        1.0
    } else {
        -1.0
    }
}

fn either_way(rng: &mut Rng) -> f64 {
    if rng.chance(0.5) {
        1.0
    } else {
        -1.0
    }
}

/// Share of a travel spent speeding up (and as much slowing down); the pace is constant between.
const RAMP: f64 = 0.2;

/// Share of a travel covered at time share `x`, at a constant pace between the ramps.
fn cruise(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    let top = 1.0 / (1.0 - RAMP);
    if x < RAMP {
        top * x * x / (2.0 * RAMP)
    } else if x > 1.0 - RAMP {
        1.0 - top * (1.0 - x) * (1.0 - x) / (2.0 * RAMP)
    } else {
        top * (x - RAMP / 2.0)
    }
}

/// One performance: the person, its timing, and what is added after the kinematics.
struct Act {
    p: Person,
    /// Index of the last frame.
    last: f64,
    /// The action's fraction x happens at frame `(onset + x * span) * last`: a late onset leaves
    /// idle time before, a short span idle time after.
    onset: f64,
    span: f64,
    /// The arm or leg the program uses.
    side: usize,
    /// Travel per leg cycle (metres): longer strides when running.
    stride: f64,
    /// Height (metres) of the bounce of each stride, for a run's flight phase.
    bounce: f64,
    /// Displacement of the whole body per frame, for the flight of a jump: the body's
    /// kinematics keep the lowest point on the floor.
    airborne: Vec<DVec3>,
}

impl Act {
    fn t(&self, x: f64) -> f64 {
        (self.onset + x * self.span) * self.last
    }

    fn env(&self, a: f64, b: f64, c: f64, d: f64) -> Env {
        Env::bump(self.t(a), self.t(b), self.t(c), self.t(d))
    }

    fn step_env(&self, a: f64, b: f64) -> Env {
        Env::step(self.t(a), self.t(b))
    }

    /// Shoulder to wrist, stretched.
    fn arm_length(&self, arm: usize) -> f64 {
        self.p.body.offsets[18 + arm].length() + self.p.body.offsets[20 + arm].length()
    }

    /// Moves the root along `route(u)` (offset from the start, heading change) as u goes from 0
    /// to 1 between fractions `x0` and `x1`, at a cruising pace.
    fn travel(&mut self, x0: f64, x1: f64, route: impl Fn(f64) -> (DVec3, f64)) {
        let (t0, t1) = (self.t(x0), self.t(x1));
        for (f, s) in self.p.specs.iter_mut().enumerate() {
            let (offset, turn) = route(cruise((f as f64 - t0) / (t1 - t0)));
            s.x += offset.x;
            s.z += offset.z;
            s.heading += turn;
        }
    }

    /// Seconds between fractions `x0` and `x1`.
    fn seconds(&self, x0: f64, x1: f64) -> f64 {
        (self.t(x1) - self.t(x0)) / FPS
    }
}

/// One performance of `SOLO_PROGRAMS[index]` by `style`: joint positions, resting on the floor at
/// a random place and heading.
fn perform(index: usize, style: &Style, rng: &mut Rng) -> Vec<Pose> {
    let prog = &SOLO_PROGRAMS[index];
    let tempo = style.speed * rng.range(0.8, 1.25);
    let frames = ((prog.seconds * FPS / tempo).round() as usize).clamp(40, 100) + 1;
    let start = DVec3::new(rng.range(-1.0, 1.0), 0.0, rng.range(-1.0, 1.0));
    let mut p = Person::new(style, frames, start, rng.range(0.0, 2.0 * PI), rng);
    p.vigour = rng.range(0.6, 1.3);
    if rng.chance(0.2) {
        p.style.left_handed = !p.style.left_handed;
    }
    rest_arms(&mut p, rng);
    let side = match prog.side {
        Named(s) => s,
        Either => p.hand(),
    };
    let onset = rng.range(0.0, 0.15);
    let span = rng.range(0.8, 1.0 - onset);
    let stride = 1.3 * style.scale;
    let airborne = vec![DVec3::ZERO; frames];
    let mut act = Act { p, last: (frames - 1) as f64, onset, span, side, stride, bounce: 0.0, airborne };
    (prog.perform)(&mut act, rng);
    act.p.gait_cycle(act.stride);
    let mut joints = act.p.all_joints();
    for (f, pose) in joints.iter_mut().enumerate() {
        let s = &act.p.specs[f];
        let lift = act.airborne[f] + UP * (act.bounce * s.gait_amp * s.gait_phase.sin().abs());
        pose.iter_mut().for_each(|v| *v += lift);
    }
    skeleton::place_on_floor(std::slice::from_mut(&mut joints));
    joints
}

fn walk_forward(a: &mut Act, rng: &mut Rng) {
    let (fw, dist) = (a.p.forward(0), rng.range(1.8, 3.2) * a.p.style.scale);
    a.travel(0.0, 1.0, |u| (fw * dist * u, 0.0));
}

/// A walk along an arc of radius r, turning left or right: the heading turns with the path. At
/// most 0.7 of a full circle: the features' heading is smoothed over 80 frames, and a clip that
/// turns nearly all the way round smooths it to almost nothing, whose direction then jumps.
fn walk_circle(a: &mut Act, rng: &mut Rng) {
    let (r, angle, turn) = (rng.range(0.8, 1.3), rng.range(1.0, 1.4) * PI, either_way(rng));
    let h0 = a.p.specs[0].heading;
    let left = |h: f64| DVec3::new(h.cos(), 0.0, -h.sin());
    a.travel(0.0, 1.0, |u| {
        let h = turn * angle * u;
        ((left(h0) - left(h0 + h)) * turn * r, h)
    });
}

fn run(a: &mut Act, rng: &mut Rng) {
    let speed = rng.range(2.3, 3.3) * a.p.style.scale;
    let (fw, dist) = (a.p.forward(0), speed * a.seconds(0.0, 1.0) * (1.0 - RAMP));
    a.travel(0.0, 1.0, |u| (fw * dist * u, 0.0));
    let (lean, bend) = (rng.range(0.15, 0.35), rng.range(1.0, 1.5));
    a.p.pose(a.env(0.0, 0.15, 0.85, 1.0), |s, w| {
        s.lean += lean * w;
        s.arms.iter_mut().for_each(|arm| arm.bend += bend * w);
    });
    a.stride = rng.range(2.0, 2.6) * a.p.style.scale;
    a.bounce = rng.range(0.03, 0.07);
}

/// A half turn on the spot, lifting the feet in turn.
fn turn_around(a: &mut Act, rng: &mut Rng) {
    let angle = (PI + rng.range(-0.3, 0.3)) * either_way(rng);
    let end = rng.range(0.55, 0.8);
    a.p.turn(a.step_env(0.1, end), angle);
    let pj = a.p.snap();
    let (steps, first) = (2 + rng.below(3), rng.below(2));
    for k in 0..steps {
        let at = |k: usize| 0.1 + (end - 0.1) * k as f64 / steps as f64;
        let (x0, x1) = (at(k), at(k + 1));
        let (leg, lift) = ((first + k) % 2, rng.range(0.06, 0.12));
        a.p.step_to(leg, a.env(x0, 0.5 * (x0 + x1), 0.5 * (x0 + x1), x1), |f| pj[f][ankle(leg)] + UP * lift);
    }
}

/// A two-footed jump taking off at fraction `at`: crouch and swing the arms back, fly `height`
/// metres up (and `forward` along the floor) for as long as gravity allows, land softly.
fn jump(a: &mut Act, at: f64, height: f64, forward: DVec3) {
    let t0 = a.t(at);
    let flight = 2.0 * (2.0 * height / 9.81).sqrt() * FPS;
    let t1 = t0 + flight;
    let dip = 0.25 + 0.6 * height;
    a.p.pose(Env::bump(t0 - 10.0, t0 - 3.0, t0 - 2.0, t0), |s, w| {
        s.crouch += dip * w;
        s.lean += 0.3 * w;
        s.arms.iter_mut().for_each(|arm| arm.swing -= 0.5 * w);
    });
    a.p.pose(Env::bump(t0 - 2.0, t0 + 1.0, t0 + 0.5 * flight, t1 + 4.0), |s, w| s.arms.iter_mut().for_each(|arm| arm.swing += 0.9 * w));
    a.p.pose(Env::bump(t0, t0 + 0.5 * flight, t0 + 0.5 * flight, t1), |s, w| s.legs.iter_mut().for_each(|leg| leg.bend += 0.5 * w));
    a.p.pose(Env::bump(t1 - 1.0, t1 + 2.0, t1 + 3.0, t1 + 12.0), |s, w| {
        s.crouch += 0.6 * dip * w;
        s.lean += 0.15 * w;
    });
    for (f, d) in a.airborne.iter_mut().enumerate() {
        let u = ((f as f64 - t0) / flight).clamp(0.0, 1.0);
        *d += UP * (4.0 * height * u * (1.0 - u)) + forward * u;
    }
}

fn jump_in_place(a: &mut Act, rng: &mut Rng) {
    let count = 1 + rng.below(2);
    for k in 0..count {
        let height = rng.range(0.15, 0.35);
        jump(a, 0.3 + 0.35 * k as f64, height, DVec3::ZERO);
    }
}

fn jump_forward(a: &mut Act, rng: &mut Rng) {
    let forward = a.p.forward(0) * rng.range(0.5, 1.1) * a.p.style.scale;
    jump(a, 0.4, rng.range(0.2, 0.35), forward);
}

/// Bends the knees by `depth` (1: the deepest squat, thighs level): the body's own crouch, with
/// the thighs raised and the knees bent further beyond its range.
fn squat(s: &mut PoseSpec, depth: f64) {
    s.crouch += depth.min(0.8);
    let beyond = (depth - 0.8).max(0.0) / 0.2;
    for leg in s.legs.iter_mut() {
        leg.swing += 0.55 * beyond;
        leg.bend += 0.9 * beyond;
    }
}

/// Down into a crouch, held to the end.
fn crouch(a: &mut Act, rng: &mut Rng) {
    let (depth, lean, arms) = (rng.range(0.65, 0.9), rng.range(0.05, 0.25), rng.range(0.0, 0.5));
    a.p.pose(a.step_env(0.15, rng.range(0.4, 0.6)), |s, w| {
        squat(s, depth * w);
        s.lean += lean * w;
        s.arms.iter_mut().for_each(|arm| arm.swing += arms * w);
    });
}

/// Down into a deep squat, arms forward for balance, and up again.
fn squat_and_stand(a: &mut Act, rng: &mut Rng) {
    let (depth, arms, hold) = (rng.range(0.9, 1.0), rng.range(0.3, 1.2), rng.range(0.45, 0.6));
    a.p.pose(a.env(0.1, 0.4, hold, hold + 0.3), |s, w| {
        squat(s, depth * w);
        s.lean += 0.2 * w;
        s.arms.iter_mut().for_each(|arm| arm.swing += arms * w);
    });
}

/// The hand raised beside the head sweeps from side to side a few times.
fn wave(a: &mut Act, rng: &mut Rng) {
    let arm = a.side;
    let pj = a.p.snap();
    let (rate, sweep, high) = (rng.range(1.5, 2.6), rng.range(0.07, 0.15), rng.range(0.15, 0.35) * a.p.style.scale);
    let (s, out, t0, hold) = (shoulder(arm), outward(arm), a.t(0.25), rng.range(0.7, 0.85));
    a.p.reach(arm, a.env(0.05, 0.25, hold, hold + 0.15), |f| {
        let beat = ((f as f64 - t0) / FPS * rate * 2.0 * PI).sin();
        pj[f][s] + UP * high + pj.lf[f] * (out * (0.2 + sweep * beat)) + pj.fw[f] * 0.1
    });
}

/// Each of `arms` stretched above the head, held, and lowered.
fn raise(a: &mut Act, rng: &mut Rng, arms: &[usize]) {
    let pj = a.p.snap();
    let hold = rng.range(0.55, 0.8);
    let e = a.env(0.1, 0.3, hold, hold + 0.18);
    for &arm in arms {
        let (s, out, len) = (shoulder(arm), outward(arm), 0.97 * a.arm_length(arm));
        let (ahead, apart) = (rng.range(0.0, 0.2), rng.range(0.0, 0.2));
        a.p.reach(arm, e, |f| pj[f][s] + (UP + pj.fw[f] * ahead + pj.lf[f] * (out * apart)).normalize() * len);
    }
}

fn raise_one(a: &mut Act, rng: &mut Rng) {
    let side = a.side;
    raise(a, rng, &[side]);
}

fn raise_both(a: &mut Act, rng: &mut Rng) {
    raise(a, rng, &[LEFT, RIGHT]);
}

/// Bent far forward at the waist, hands towards the knees or shins, and back up.
fn bend_forward(a: &mut Act, rng: &mut Rng) {
    let (depth, low, hold) = (rng.range(0.9, 1.3), rng.range(0.0, 0.2), rng.range(0.45, 0.6));
    let e = a.env(0.1, 0.35, hold, hold + 0.3);
    a.p.pose(e, |s, w| {
        s.lean += depth * w;
        s.head_pitch += 0.15 * w;
    });
    let pj = a.p.snap();
    for side in [LEFT, RIGHT] {
        a.p.reach(side, e, |f| pj[f][knee(side)] + pj.fw[f] * 0.12 - UP * low);
    }
}

/// The head (and a little the chest) turns to one side, then to the other.
fn look_around(a: &mut Act, rng: &mut Rng) {
    let (yaw, pitch, twist, first) = (rng.range(0.55, 0.9), rng.range(-0.15, 0.15), rng.range(0.1, 0.3), either_way(rng));
    for (sign, e) in [(first, a.env(0.0, 0.15, 0.3, 0.45)), (-first, a.env(0.4, 0.55, 0.75, 0.95))] {
        a.p.adjust(e, |s, w| {
            s.head_yaw += sign * yaw * w;
            s.head_pitch += pitch * w;
            s.twist += sign * twist * w;
        });
    }
}

fn sidestep(a: &mut Act, rng: &mut Rng) {
    let dir = a.p.left(0) * outward(a.side);
    let dist = rng.range(0.8, 1.6) * a.p.style.scale;
    a.travel(0.0, 1.0, |u| (dir * dist * u, 0.0));
}

/// A straight punch into the air, once or twice, the chest turning into it.
fn thrust(a: &mut Act, rng: &mut Rng) {
    let arm = a.side;
    let pj = a.p.snap();
    let (s, out, len, high) = (shoulder(arm), outward(arm), a.arm_length(arm), rng.range(-0.1, 0.1));
    let wind = |f: usize| pj[f][s] - pj.fw[f] * wind_back(0.0) + UP * 0.02;
    let hit = |f: usize| pj[f][s] + (pj.fw[f] - pj.lf[f] * (0.15 * out) + UP * high).normalize() * (0.97 * len);
    for k in 0..1 + rng.below(2) {
        let o = 0.3 * k as f64;
        a.p.reach(arm, a.env(0.1 + o, 0.2 + o, 0.22 + o, 0.28 + o), wind);
        a.p.reach(arm, a.env(0.22 + o, 0.3 + o, 0.34 + o, 0.5 + o), hit);
        // Turning towards the other side brings the punching shoulder forward.
        let twist = -out * rng.range(0.15, 0.35);
        a.p.adjust(a.env(0.2 + o, 0.3 + o, 0.34 + o, 0.5 + o), |sp, w| {
            sp.twist += twist * w;
            sp.lean += 0.1 * w;
        });
    }
}

/// The arm raised high above the head chops down in front, once or twice.
fn overhead_swing(a: &mut Act, rng: &mut Rng) {
    let arm = a.side;
    let pj = a.p.snap();
    let (s, len, scale) = (shoulder(arm), a.arm_length(arm), a.p.style.scale);
    let above = |f: usize| pj[f][s] + UP * (0.45 * scale) - pj.fw[f] * 0.05;
    let down = |f: usize| pj[f][s] + (pj.fw[f] * 0.8 - UP * 0.6).normalize() * (0.95 * len);
    for k in 0..1 + rng.below(2) {
        let o = 0.3 * k as f64;
        a.p.reach(arm, a.env(0.1 + o, 0.25 + o, 0.3 + o, 0.36 + o), above);
        a.p.reach(arm, a.env(0.3 + o, 0.38 + o, 0.42 + o, 0.55 + o), down);
        a.p.adjust(a.env(0.3 + o, 0.38 + o, 0.42 + o, 0.6 + o), |sp, w| sp.lean += 0.3 * w);
    }
}

/// Thrown back: quick steps backwards, leaning back, arms out for balance.
fn stagger_back(a: &mut Act, rng: &mut Rng) {
    let (t0, frames, dist) = (a.t(0.15), rng.range(12.0, 20.0), rng.range(0.5, 1.1));
    a.p.shift(Env::step(t0, t0 + frames), -a.p.forward(0) * dist);
    let (lean, wobble) = (rng.range(0.2, 0.45), rng.range(-0.12, 0.12));
    a.p.adjust(Env::bump(t0, t0 + 3.0, t0 + 6.0, t0 + frames + 10.0), |s, w| {
        s.lean -= lean * w;
        s.side += wobble * w;
        s.head_pitch -= 0.2 * w;
        s.arms.iter_mut().for_each(|arm| arm.spread += 0.5 * w);
    });
}

/// Jerked back at the head, then hunched with a hand on it.
fn recoil_holding_head(a: &mut Act, rng: &mut Rng) {
    let t0 = a.t(0.2);
    let (back, turn) = (rng.range(0.1, 0.3), rng.range(-0.4, 0.4));
    a.p.shift(Env::step(t0, t0 + 10.0), -a.p.forward(0) * back);
    a.p.adjust(Env::bump(t0, t0 + 3.0, t0 + 8.0, t0 + 25.0), |s, w| {
        s.lean -= 0.25 * w;
        s.head_pitch -= 0.35 * w;
        s.head_yaw += turn * w;
    });
    let (end, hunch) = (a.t(rng.range(0.75, 0.85)), rng.range(0.1, 0.3));
    a.p.adjust(Env::bump(t0 + 8.0, t0 + 14.0, end, end + 8.0), |s, w| {
        s.lean += hunch * w;
        s.head_pitch += 0.3 * w;
    });
    let (arm, pj) = (a.side, a.p.snap());
    let out = outward(arm);
    a.p.reach(arm, Env::bump(t0 + 2.0, t0 + 8.0, end, end + 8.0), |f| pj[f][HEAD] + pj.fw[f] * 0.09 + pj.lf[f] * (0.05 * out));
}

/// Bent over with both hands on the belly, a small step back.
fn double_over(a: &mut Act, rng: &mut Rng) {
    let (t0, hold) = (a.t(0.2), a.t(rng.range(0.6, 0.8)));
    let e = Env::bump(t0, t0 + 6.0, hold, hold + 12.0);
    let (lean, crouch) = (rng.range(0.45, 0.8), rng.range(0.05, 0.25));
    a.p.pose(e, |s, w| {
        s.lean += lean * w;
        s.crouch += crouch * w;
        s.head_pitch += 0.3 * w;
    });
    a.p.shift(Env::step(t0, t0 + 10.0), -a.p.forward(0) * rng.range(0.05, 0.25));
    let pj = a.p.snap();
    for arm in [LEFT, RIGHT] {
        a.p.reach(arm, e, |f| pj[f][BELLY] + pj.fw[f] * 0.14 + pj.lf[f] * (0.06 * outward(arm)) - UP * 0.03);
    }
}

/// The hand goes out to a point in front and comes back to the chest as if holding something.
fn reach_and_grasp(a: &mut Act, rng: &mut Rng) {
    let (arm, pj) = (a.side, a.p.snap());
    let (ahead, height, out) = (rng.range(0.45, 0.6) * a.p.style.scale, rng.range(-0.2, 0.1), outward(arm));
    a.p.reach(arm, a.env(0.1, 0.3, 0.38, 0.5), |f| pj[f][SPINE3] + pj.fw[f] * ahead + UP * height + pj.lf[f] * (0.12 * out));
    a.p.reach(arm, a.env(0.38, 0.5, 0.75, 0.9), |f| pj[f][SPINE3] + pj.fw[f] * 0.22 - UP * 0.1 + pj.lf[f] * (0.05 * out));
    a.p.adjust(a.env(0.1, 0.3, 0.38, 0.5), |s, w| s.lean += 0.2 * w);
}

fn hold_out(a: &mut Act, rng: &mut Rng) {
    let (arm, pj) = (a.side, a.p.snap());
    let (ahead, low, out, hold) = (rng.range(0.4, 0.55) * a.p.style.scale, rng.range(0.05, 0.2), outward(arm), rng.range(0.6, 0.8));
    a.p.reach(arm, a.env(0.1, 0.3, hold, hold + 0.2), |f| pj[f][SPINE3] + pj.fw[f] * ahead - UP * low + pj.lf[f] * (0.1 * out));
}

/// The knee comes up and the foot stamps down just in front, once or twice.
fn stamp(a: &mut Act, rng: &mut Rng) {
    let (leg, pj) = (a.side, a.p.snap());
    let stamps = 1 + rng.below(2);
    for k in 0..stamps {
        let (o, raise) = (0.35 * k as f64, rng.range(0.45, 0.7) * a.p.style.scale);
        a.p.step_to(leg, a.env(0.1 + o, 0.2 + o, 0.22 + o, 0.27 + o), |f| pj[f][hip(leg)] + pj.fw[f] * 0.3 - UP * raise);
        a.p.step_to(leg, a.env(0.22 + o, 0.28 + o, 0.36 + o, 0.45 + o), |f| pj[f][ankle(leg)] + pj.fw[f] * 0.12);
    }
    let end = 0.35 * (stamps - 1) as f64;
    a.p.adjust(a.env(0.1, 0.25, 0.3 + end, 0.45 + end), |s, w| s.crouch += 0.1 * w);
}

/// Knee up, the leg snaps out in front, leaning back, and down again.
fn kick(a: &mut Act, rng: &mut Rng) {
    let (leg, pj, scale) = (a.side, a.p.snap(), a.p.style.scale);
    let (raise, ahead, low, lean) = (rng.range(0.3, 0.5) * scale, rng.range(0.55, 0.72) * scale, rng.range(0.15, 0.45) * scale, rng.range(0.05, 0.25));
    a.p.step_to(leg, a.env(0.2, 0.3, 0.32, 0.36), |f| pj[f][hip(leg)] + pj.fw[f] * 0.35 - UP * raise);
    a.p.step_to(leg, a.env(0.32, 0.4, 0.44, 0.6), |f| pj[f][hip(leg)] + pj.fw[f] * ahead - UP * low);
    a.p.adjust(a.env(0.25, 0.38, 0.45, 0.6), |s, w| s.lean -= lean * w);
}

/// One step forward, both hands driven out from the chest, leaning in.
fn step_and_push(a: &mut Act, rng: &mut Rng) {
    let step = rng.range(0.3, 0.55) * a.p.style.scale;
    a.p.shift(a.step_env(0.1, 0.4), a.p.forward(0) * step);
    let lean = rng.range(0.15, 0.35);
    a.p.adjust(a.env(0.15, 0.4, 0.5, 0.7), |s, w| s.lean += lean * w);
    let pj = a.p.snap();
    let (drive, extend) = (rng.range(0.25, 0.35), a.step_env(0.3, 0.42));
    for arm in [LEFT, RIGHT] {
        let chest = |f: usize| pj[f][SPINE3] + pj.lf[f] * (0.12 * outward(arm)) + UP * 0.02;
        a.p.reach(arm, a.env(0.15, 0.35, 0.5, 0.7), |f| chest(f) + pj.fw[f] * (0.25 + drive * extend.at(f)));
    }
}

fn step_back(a: &mut Act, rng: &mut Rng) {
    let dist = rng.range(0.4, 0.9) * a.p.style.scale;
    a.p.shift(a.step_env(0.1, rng.range(0.5, 0.8)), -a.p.forward(0) * dist);
}

/// A bow from the waist, now and then with a hand on the chest.
fn bow(a: &mut Act, rng: &mut Rng) {
    let (depth, hold) = (rng.range(0.5, 0.9), rng.range(0.4, 0.6));
    let e = a.env(0.1, 0.3, hold, hold + 0.25);
    a.p.adjust(e, |s, w| {
        s.lean += depth * w;
        s.head_pitch += 0.2 * w;
    });
    if rng.chance(0.3) {
        let (arm, pj) = (a.side, a.p.snap());
        a.p.reach(arm, e, |f| pj[f][SPINE3] + pj.fw[f] * 0.12 - pj.lf[f] * (0.05 * outward(arm)));
    }
}

/// The arm straight out, a little to its own side, the head turned along it.
fn point(a: &mut Act, rng: &mut Rng) {
    let (arm, pj) = (a.side, a.p.snap());
    let (s, len) = (shoulder(arm), a.arm_length(arm));
    let (yaw, pitch, hold) = (outward(arm) * rng.range(-0.2, 0.5), rng.range(-0.1, 0.4), rng.range(0.6, 0.8));
    let e = a.env(0.1, 0.3, hold, hold + 0.2);
    a.p.reach(arm, e, |f| pj[f][s] + (pj.fw[f] * yaw.cos() + pj.lf[f] * yaw.sin() + UP * pitch).normalize() * (0.98 * len));
    a.p.adjust(e, |sp, w| sp.head_yaw += 0.5 * yaw * w);
}

/// Both hands in front of the eyes, close together, head bent to them.
fn photo(a: &mut Act, rng: &mut Rng) {
    let pj = a.p.snap();
    let hold = rng.range(0.6, 0.8);
    let e = a.env(0.1, 0.3, hold, hold + 0.18);
    for arm in [LEFT, RIGHT] {
        a.p.reach(arm, e, |f| pj[f][HEAD] + pj.fw[f] * 0.22 + pj.lf[f] * (0.08 * outward(arm)) - UP * 0.04);
    }
    a.p.adjust(e, |s, w| s.head_pitch += 0.08 * w);
}

/// Both arms straight ahead, hands together at shoulder height, kicking up at each of one to
/// three shots.
fn aim(a: &mut Act, rng: &mut Rng) {
    let pj = a.p.snap();
    let len = 0.92 * a.arm_length(LEFT).min(a.arm_length(RIGHT));
    let high = rng.range(-0.05, 0.1);
    let shots: Vec<f64> = (0..1 + rng.below(3)).map(|k| a.t(0.4 + 0.12 * k as f64)).collect();
    let aim_at = |f: usize| {
        let kick: f64 = shots.iter().map(|&t0| Env::bump(t0, t0 + 1.0, t0 + 1.0, t0 + 4.0).at(f)).sum();
        (pj[f][shoulder(LEFT)] + pj[f][shoulder(RIGHT)]) * 0.5 + (pj.fw[f] + UP * high).normalize() * len + UP * (0.06 * kick)
    };
    for arm in [LEFT, RIGHT] {
        a.p.reach(arm, a.env(0.1, 0.3, 0.8, 0.95), |f| aim_at(f) + pj.lf[f] * (0.03 * outward(arm)));
    }
}

/// Forearms up before the face, head tucked, a small step back.
fn shield(a: &mut Act, rng: &mut Rng) {
    let (t0, hold) = (a.t(0.15), a.t(rng.range(0.6, 0.8)));
    a.p.shift(Env::step(t0, t0 + 10.0), -a.p.forward(0) * rng.range(0.05, 0.3));
    let e = Env::bump(t0, t0 + 5.0, hold, hold + 10.0);
    a.p.adjust(e, |s, w| {
        s.lean -= 0.15 * w;
        s.head_pitch += 0.25 * w;
        s.crouch += 0.1 * w;
    });
    let pj = a.p.snap();
    for arm in [LEFT, RIGHT] {
        a.p.reach(arm, e, |f| pj[f][HEAD] + pj.fw[f] * 0.2 + pj.lf[f] * (0.06 * outward(arm)) - UP * 0.06);
    }
}

/// Both hands pressed to the chest, sagging forward.
fn clutch_chest(a: &mut Act, rng: &mut Rng) {
    let (t0, hold) = (a.t(0.2), a.t(rng.range(0.65, 0.85)));
    let e = Env::bump(t0, t0 + 6.0, hold, hold + 15.0);
    let (crouch, lean) = (rng.range(0.05, 0.3), rng.range(0.15, 0.4));
    a.p.pose(e, |s, w| {
        s.crouch += crouch * w;
        s.lean += lean * w;
        s.head_pitch += 0.2 * w;
    });
    let pj = a.p.snap();
    for arm in [LEFT, RIGHT] {
        a.p.reach(arm, e, |f| pj[f][SPINE3] + pj.fw[f] * 0.13 + pj.lf[f] * (0.04 * outward(arm)) - UP * 0.02);
    }
}

/// Tipping over backwards onto the floor, arms flung out.
fn fall_back(a: &mut Act, rng: &mut Rng) {
    let (t0, frames, fall) = (a.t(0.2), rng.range(16.0, 26.0), rng.range(1.2, 1.5));
    a.p.shift(Env::step(t0, t0 + 0.7 * frames), -a.p.forward(0) * rng.range(0.25, 0.6));
    a.p.pose(Env::step(t0 + 2.0, t0 + frames), |s, w| {
        s.tilt -= fall * w;
        s.crouch += 0.2 * w;
        s.head_pitch += 0.3 * w;
        s.arms.iter_mut().for_each(|arm| arm.spread += 0.6 * w);
    });
}

/// The hand to the mouth, the head tipping back to drink.
fn drink(a: &mut Act, rng: &mut Rng) {
    let (arm, pj, hold) = (a.side, a.p.snap(), rng.range(0.65, 0.8));
    a.p.reach(arm, a.env(0.1, 0.3, hold, hold + 0.15), |f| pj[f][HEAD] + pj.fw[f] * 0.12 - UP * 0.06);
    let tip = rng.range(0.2, 0.4);
    a.p.adjust(a.env(0.3, 0.4, hold - 0.05, hold + 0.05), |s, w| s.head_pitch -= tip * w);
}

/// A fist in front of the chest beats three times, then the hand is thrown forward.
fn fist_pump(a: &mut Act, rng: &mut Rng) {
    let (arm, pj) = (a.side, a.p.snap());
    let out = outward(arm);
    let (t0, period) = (a.t(0.2), (a.t(0.65) - a.t(0.2)) / 3.0);
    let t_end = t0 + 3.0 * period;
    let depth = rng.range(0.06, 0.1);
    let pump = |f: usize| {
        let beat = (2.0 * PI * (f as f64 - t0) / period).sin();
        pj[f][SPINE3] + pj.fw[f] * 0.3 + pj.lf[f] * (0.1 * out) - UP * (0.05 + depth * beat)
    };
    a.p.reach(arm, Env::bump(t0 - 6.0, t0, t_end, t_end + 4.0), pump);
    a.p.reach(arm, Env::bump(t_end, t_end + 4.0, a.t(0.85), a.t(0.97)), |f| pj[f][SPINE3] + pj.fw[f] * 0.45 + pj.lf[f] * (0.05 * out) - UP * 0.05);
}

/// Arms spread wide and then wrapped across the front of the chest, one above the other.
fn open_and_wrap(a: &mut Act, rng: &mut Rng) {
    let pj = a.p.snap();
    let hold = rng.range(0.7, 0.85);
    for (arm, height) in [(LEFT, 0.03), (RIGHT, -0.05)] {
        let (s, out, len) = (shoulder(arm), outward(arm), a.arm_length(arm));
        a.p.reach(arm, a.env(0.1, 0.3, 0.35, 0.5), |f| pj[f][s] + (pj.lf[f] * (0.8 * out) + pj.fw[f] * 0.5 + UP * 0.1).normalize() * (0.95 * len));
        a.p.reach(arm, a.env(0.38, 0.55, hold, hold + 0.13), |f| pj[f][SPINE3] + pj.fw[f] * 0.25 - pj.lf[f] * (0.12 * out) + UP * height);
    }
}

/// Squat with both hands to the floor in front, and stand holding the thing at the waist.
fn pick_up(a: &mut Act, rng: &mut Rng) {
    let (depth, lean) = (rng.range(0.7, 0.95), rng.range(0.25, 0.45));
    a.p.pose(a.env(0.1, 0.3, 0.38, 0.6), |s, w| {
        squat(s, depth * w);
        s.lean += lean * w;
    });
    let pj = a.p.snap();
    let floor = |f: usize| DVec3::new(pj[f][0].x, 0.0, pj[f][0].z);
    let hold = rng.range(0.8, 0.9);
    for arm in [LEFT, RIGHT] {
        let apart = |f: usize| pj.lf[f] * (0.15 * outward(arm));
        a.p.reach(arm, a.env(0.1, 0.3, 0.36, 0.5), |f| floor(f) + pj.fw[f] * 0.35 + UP * 0.15 + apart(f));
        a.p.reach(arm, a.env(0.36, 0.55, hold, hold + 0.1), |f| pj[f][0] + pj.fw[f] * 0.3 + UP * 0.1 + apart(f));
    }
}

/// Head and upper body turn to look behind over one shoulder.
fn glance_back(a: &mut Act, rng: &mut Rng) {
    let (sign, yaw, twist, hold) = (outward(a.side), rng.range(0.7, 1.0), rng.range(0.2, 0.45), rng.range(0.55, 0.75));
    a.p.adjust(a.env(0.15, 0.35, hold, hold + 0.2), |s, w| {
        s.head_yaw += sign * yaw * w;
        s.twist += sign * twist * w;
    });
}

/// One sample of the single-person set.
pub struct SoloSample {
    pub entry: SampleEntry,
    pub arrays: SoloArrays,
}

/// Sample `index` of `split`, fully determined by (seed, split, index): the programs take
/// turns, the performer and phrasing are drawn.
pub fn make_solo_sample(seed: u64, split: usize, index: usize) -> Result<SoloSample> {
    let mut rng = Rng::derive(seed, 20 + split as u64, index as u64);
    let class = index % SOLO_PROGRAMS.len();
    let prog = &SOLO_PROGRAMS[class];
    let pool = solo_split_performers(split);
    let performer = pool.start + rng.below(pool.len());
    let sentence = prog.phrasings[rng.below(prog.phrasings.len())];
    let joints = perform(class, &Style::performer(seed, performer), &mut rng);
    let arrays = SoloArrays::from_joints(joints)?;
    let id = format!("{}{index:05}", SPLITS[split]);
    let entry = SampleEntry {
        path: format!("{}/{id}", SPLITS[split]),
        id,
        split: SPLITS[split].to_string(),
        class_id: class,
        class_name: prog.name.to_string(),
        symmetric: true,
        sentence_actor: sentence.to_string(),
        sentence_receiver: sentence.to_string(),
        actor_slot: None,
        annotation_rank: 0,
        performers: [performer as u32; 2],
        frames: arrays.frames(),
    };
    Ok(SoloSample { entry, arrays })
}

/// The manifest's classes: one per program, its first phrasing as both sentences.
fn solo_classes() -> Vec<ClassEntry> {
    SOLO_PROGRAMS
        .iter()
        .enumerate()
        .map(|(id, p)| ClassEntry {
            id,
            ntu_action: 0,
            name: p.name.to_string(),
            symmetric: true,
            active: p.phrasings[0].to_string(),
            passive: p.phrasings[0].to_string(),
        })
        .collect()
}

/// Writes the single-person set into `out`: manifest.json and one folder per sample, no
/// norm.json (it is normalised with an interaction set's statistics).
pub fn write_solo_dataset(out: &Path, cfg: &SynthConfig, show_progress: bool) -> Result<Manifest> {
    if cfg.counts[0] == 0 {
        bail!("--train must be at least 1 (pretraining needs train samples)");
    }
    let bar = progress_bar(cfg.counts.iter().sum(), show_progress, "synth-solo");
    let mut entries = Vec::new();
    let mut hasher = Sha256::new();
    for (split, &count) in cfg.counts.iter().enumerate() {
        for index in 0..count {
            let s = make_solo_sample(cfg.seed, split, index)?;
            write_sample_folder(out, &s.entry, &mut hasher, |dir, h| s.arrays.write(dir, h))?;
            entries.push(s.entry);
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    let manifest = Manifest::solo(cfg.seed, FPS, dataset::hex(&hasher.finalize()), solo_classes(), entries);
    dataset::write_json(&out.join("manifest.json"), &manifest)?;
    Ok(manifest)
}
