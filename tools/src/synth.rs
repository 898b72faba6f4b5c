//! `failrag-agent dataset synth`: a synthetic robot-cell dataset of the method paper's five operations (§IV-A,
//! Table I), rendered as simple 2-D scenes, deterministic from a seed.
//!
//! Each {operation, scenario, rate} gets `instances` recordings. A recording is one operation cycle sampled at the
//! rate's N frames (the paper's gradations: 5 rates per operation from Table I's range, N = 5, 10, 15, 20, 25, so a
//! window spans the same cycle at every rate). What tells Table I's scenarios apart is motion over the cycle — where
//! the box ends, whether the stack stays on the base; the time-only scenarios ([`Timing::Warp`]: a pause, a slow
//! motion, a retried grasp) are the normal scene on a disturbed clock, so that only the sequence tells them apart.
//! Instances differ as recordings do: lighting and tint, camera offset, zoom and tilt, object colours and sizes,
//! sensor noise, timing jitter and phase, and sometimes a partial occlusion, motion blur, mains flicker, a person
//! passing behind the cell, and JPEG quality, so retrieval is never a pixel-identity test. [`LookSet::Reserved`]
//! draws another camera, room and kit, for figures nothing was tuned on.
//!
//! The operations' prompts and answer templates are those of `deploy/examples/paper-operations.toml` (compiled in),
//! so the generated dataset and that example config cannot disagree. Besides the dataset, `replay/` holds fresh
//! recordings (never in the dataset) for the camera bridge: per operation one window per scenario, in order.

use crate::splitmix::SplitMix64 as Rng;
use anyhow::{bail, Context, Result};
use failrag_method::config::AgentConfig;
use image::{Rgb, RgbImage};
use serde_json::json;
use std::f32::consts::PI;
use std::path::Path;

/// The example config the operations' prompts and templates come from.
pub const PAPER_OPERATIONS_TOML: &str = include_str!("../../deploy/examples/paper-operations.toml");

/// Frames per window of the five rate gradations (the paper's 5, 10, 15, 20, 25).
pub const FRAMES_PER_GRADATION: [u32; 5] = [5, 10, 15, 20, 25];

/// One failure object's state in a scenario: the object, its sub-failure (anomalous), and why.
type Fault = (&'static str, &'static str);

pub struct ScenarioSpec {
    pub name: &'static str,
    /// The anomalous objects and their sub-failures; every other object of the template is normal.
    pub faults: &'static [Fault],
    pub reason: &'static str,
    /// How the scenario is drawn: its own scene, or the normal scene on a disturbed clock.
    pub timing: Timing,
}

/// Whether a scenario shows in a single frame or only in time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Timing {
    /// The scenario's own scene: some frame of it is unlike any frame of the normal cycle (a box upside down, a
    /// stack on the floor). Table I's variations.
    Scene,
    /// The normal scene on a disturbed clock: every frame is one the normal cycle also shows, only the course in
    /// time differs — a failure only the sequence (the composite, or the frames in order) can reveal.
    Warp(Warp),
}

/// A disturbed clock: maps the recording's time `t` in [0, 1] to the normal cycle's time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Warp {
    /// The motion stops at `at` for `len` of the cycle, then goes on where it stopped (the cycle runs late).
    Pause { at: f32, len: f32 },
    /// The motion runs at `factor` of its speed.
    Slow { factor: f32 },
    /// At `at` the motion backs off for `back` of the cycle and comes again (a retried grasp).
    Retry { at: f32, back: f32 },
}

impl Warp {
    pub fn apply(self, t: f32) -> f32 {
        let w = match self {
            Self::Pause { at, .. } if t < at => t,
            Self::Pause { at, len } if t < at + len => at,
            Self::Pause { len, .. } => t - len,
            Self::Slow { factor } => t * factor,
            Self::Retry { at, .. } if t < at => t,
            Self::Retry { at, back } if t < at + back => at - (t - at),
            Self::Retry { at, back } if t < at + 2.0 * back => at - back + (t - at - back),
            Self::Retry { back, .. } => t - 2.0 * back,
        };
        w.clamp(0.0, 1.0)
    }
}

pub struct OperationSpec {
    pub name: &'static str,
    /// Table I's range in 5 gradations.
    pub rates_hz: [f32; 5],
    pub scenarios: &'static [ScenarioSpec],
}

const fn sc(name: &'static str, faults: &'static [Fault], reason: &'static str) -> ScenarioSpec {
    ScenarioSpec { name, faults, reason, timing: Timing::Scene }
}

/// A time-only scenario: the normal scene on the clock `warp`.
const fn timed(name: &'static str, warp: Warp, faults: &'static [Fault], reason: &'static str) -> ScenarioSpec {
    ScenarioSpec { name, faults, reason, timing: Timing::Warp(warp) }
}

/// The paper's five operations with their variations (Table I: 6, 3, 3, 2, 2), and after them one time-only
/// scenario each (a pause, a slow motion, a retried grasp), which no single frame tells from normal.
pub const OPERATIONS: [OperationSpec; 5] = [
    OperationSpec {
        name: "palletizing",
        rates_hz: [0.05, 0.1, 0.15, 0.2, 0.27],
        scenarios: &[
            sc("normal", &[], "The box goes from the conveyor onto the pallet, open side down."),
            sc(
                "irregular_box_size",
                &[("payload", "irregular_size"), ("overall_operation", "incomplete")],
                "An oversized box is carried to the pallet and overhangs it.",
            ),
            sc(
                "box_upside_down",
                &[("payload", "upside_down"), ("overall_operation", "wrong_orientation")],
                "The box arrives open side up and is placed on the pallet without being flipped.",
            ),
            sc(
                "misplaced_station",
                &[
                    ("flipping_station", "misplaced_station"),
                    ("payload", "dropped"),
                    ("overall_operation", "incomplete"),
                ],
                "The flipping station is not where the robot expects it; the box is released beside it and falls.",
            ),
            sc(
                "gripper_failure",
                &[("robot_arm", "suction_gripper"), ("payload", "dropped"), ("overall_operation", "incomplete")],
                "The suction gripper loses the box half-way to the pallet.",
            ),
            sc(
                "joint_limit",
                &[("robot_arm", "joint_limit"), ("overall_operation", "incomplete")],
                "The arm stops half-way at a joint limit with the box still held.",
            ),
            timed(
                "arm_paused",
                Warp::Pause { at: 0.35, len: 0.3 },
                &[("robot_arm", "paused"), ("overall_operation", "delayed")],
                "The arm stops mid-carry with the box held, then goes on; the box is still not on the pallet when the \
                 cycle should end.",
            ),
        ],
    },
    OperationSpec {
        name: "moma_transport",
        rates_hz: [0.5, 1.0, 1.5, 2.0, 2.5],
        scenarios: &[
            sc("normal", &[], "The base carries the stack across the floor; the stack stays in place."),
            sc(
                "stack_shifted",
                &[("mobile_base", "harsh_acceleration"), ("payload", "shifted"), ("overall_operation", "delayed")],
                "The base accelerates hard and the upper boxes slide back on the platform.",
            ),
            sc(
                "stack_fallen",
                &[("mobile_base", "harsh_acceleration"), ("payload", "fallen"), ("overall_operation", "payload_lost")],
                "The top box slides off the platform on acceleration and is left on the floor.",
            ),
            timed(
                "slow_transport",
                Warp::Slow { factor: 0.6 },
                &[("mobile_base", "slow"), ("overall_operation", "delayed")],
                "The base drives at a fraction of its speed; the stack is far from the goal when the cycle should end.",
            ),
        ],
    },
    OperationSpec {
        name: "depalletizing",
        rates_hz: [0.5, 1.0, 1.5, 2.0, 2.5],
        scenarios: &[
            sc("normal", &[], "The package is taken from the pallet and carried away by the conveyor."),
            sc(
                "failed_pick",
                &[("robot_arm", "failed_pick"), ("pallet", "package_left"), ("overall_operation", "incomplete")],
                "The gripper slips on the shrink wrap; the arm moves to the conveyor empty.",
            ),
            sc(
                "loose_grasp",
                &[("robot_arm", "loose_grasp"), ("payload", "dropped"), ("overall_operation", "incomplete")],
                "The grasp loosens and the package falls between pallet and conveyor.",
            ),
            timed(
                "retried_pick",
                Warp::Retry { at: 0.15, back: 0.12 },
                &[("robot_arm", "retried_grasp"), ("overall_operation", "delayed")],
                "The first grasp does not hold: the arm backs off and grasps again before it carries the package.",
            ),
        ],
    },
    OperationSpec {
        name: "moma_traverse",
        rates_hz: [0.5, 1.0, 1.5, 2.0, 2.5],
        scenarios: &[
            sc("normal", &[], "The base drives from A to B along the aisle."),
            sc(
                "unmapped_obstacle",
                &[
                    ("mobile_base", "collision"),
                    ("environment", "unmapped_obstacle"),
                    ("overall_operation", "goal_not_reached"),
                ],
                "A crate not in the map stands in the aisle; the base runs into it and stops.",
            ),
            timed(
                "stop_and_go",
                Warp::Pause { at: 0.3, len: 0.35 },
                &[("mobile_base", "unexpected_stop"), ("overall_operation", "delayed")],
                "The base stops in the open aisle for no visible reason, then drives on and arrives late.",
            ),
        ],
    },
    OperationSpec {
        name: "assembly",
        rates_hz: [0.2, 0.4, 0.6, 0.8, 1.0],
        scenarios: &[
            sc("normal", &[], "Each component is moved from the tray into its slot in the fixture."),
            sc(
                "fixture_shifted",
                &[("fixture", "shifted"), ("component", "misplaced"), ("overall_operation", "wrong_assembly")],
                "The fixture is shifted; the components are put where the slots should be, beside them.",
            ),
            timed(
                "paused_between_steps",
                Warp::Pause { at: 0.33, len: 0.3 },
                &[("robot_arm", "paused"), ("overall_operation", "delayed")],
                "The arm waits after the first component before it takes the next; the last is not placed in time.",
            ),
        ],
    },
];

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub seed: u64,
    /// Operation names; empty = all five.
    pub operations: Vec<String>,
    pub instances: usize,
    pub width: u32,
    pub height: u32,
    /// How many of the five rate gradations, from the slowest.
    pub gradations: usize,
    /// The family of looks ([`LookSet`]).
    pub look: LookSet,
}

/// Which family of looks recordings are drawn from. `Tuned` is the look every figure and every choice of the method
/// is made on; `Reserved` differs in camera pose, lighting, palette, clutter and object shapes and is kept for
/// reporting only: nothing is ever tuned on it, so its figures say whether a gain carries over to recordings that
/// look different.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum LookSet {
    #[default]
    Tuned,
    Reserved,
}

impl LookSet {
    pub fn parse(text: &str) -> Option<Self> {
        match text.trim() {
            "tuned" => Some(Self::Tuned),
            "reserved" => Some(Self::Reserved),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Tuned => "tuned",
            Self::Reserved => "reserved",
        }
    }
}

/// A person walking behind the cell: a moving shape the scenarios do not depend on, on the real clock.
#[derive(Debug, Clone, Copy)]
struct Distractor {
    /// Where it enters (world x at t = 0) and how far it walks in a cycle (negative: right to left).
    x0: f32,
    speed: f32,
    height: f32,
    rgb: [f32; 3],
}

/// How one recording differs from another of the same scenario.
#[derive(Debug, Clone)]
struct Look {
    brightness: f32,
    tint: [f32; 3],
    /// Camera: offset (world units), zoom, tilt (radians).
    offset: (f32, f32),
    zoom: f32,
    tilt: f32,
    noise: f32,
    occluder: Option<[f32; 4]>,
    /// Object colour shift per channel and size scale.
    colour_shift: [f32; 3],
    size: f32,
    /// Boxes' width over height (1: square).
    aspect: f32,
    /// Wall (top, bottom of its gradient) and floor colours.
    wall: [[f32; 3]; 2],
    floor: [f32; 3],
    /// Static objects behind the cell (cabinets, bins): centre x, centre y, width, height, colour.
    clutter: Vec<Shape>,
    /// Cycle phase offset and per-frame timing jitter (fractions of the cycle / of a frame period).
    phase: f32,
    jitter: f32,
    /// Exposure as a share of the cycle: each frame is the mean of the scene at t − e, t, t + e (motion blur).
    blur: Option<f32>,
    /// Mains flicker: brightness × (1 + amplitude · sin(2π · cycles · frame / N + phase)).
    flicker: Option<(f32, f32, f32)>,
    distractor: Option<Distractor>,
    /// JPEG quality the recording is stored at.
    jpeg_quality: u8,
}

impl Look {
    /// No variation at all: the scene as drawn, for tests that compare scenes.
    fn plain() -> Self {
        Self {
            brightness: 1.0,
            tint: [1.0; 3],
            offset: (0.0, 0.0),
            zoom: 1.0,
            tilt: 0.0,
            noise: 0.0,
            occluder: None,
            colour_shift: [0.0; 3],
            size: 1.0,
            aspect: 1.0,
            wall: [[200.0, 200.0, 190.0], [168.0, 172.0, 166.0]],
            floor: [120.0, 115.0, 105.0],
            clutter: Vec::new(),
            phase: 0.0,
            jitter: 0.0,
            blur: None,
            flicker: None,
            distractor: None,
            jpeg_quality: 90,
        }
    }

    fn draw(rng: &mut Rng, set: LookSet) -> Self {
        let occluded = rng.unit() < 0.3;
        let occluder = occluded.then(|| {
            let w = rng.range(0.1, 0.2);
            let left = rng.unit() < 0.5;
            [if left { 0.0 } else { WORLD_W - w }, rng.range(0.0, 0.5), w, rng.range(0.2, 0.45)]
        });
        let sign = |rng: &mut Rng| if rng.unit() < 0.5 { -1.0 } else { 1.0 };
        let mut look = Self {
            brightness: rng.range(0.75, 1.2),
            tint: [rng.range(0.92, 1.08), rng.range(0.95, 1.05), rng.range(0.92, 1.08)],
            offset: (rng.range(-0.04, 0.04), rng.range(-0.03, 0.03)),
            zoom: rng.range(0.94, 1.06),
            tilt: rng.range(-2.0, 2.0) * PI / 180.0,
            noise: rng.range(2.0, 7.0),
            occluder,
            colour_shift: [rng.range(-18.0, 18.0), rng.range(-18.0, 18.0), rng.range(-18.0, 18.0)],
            size: rng.range(0.9, 1.1),
            phase: rng.range(-0.03, 0.03),
            jitter: rng.range(0.0, 0.3),
            // The realism every look has: blur, flicker, a passer-by, compression.
            blur: (rng.unit() < 0.5).then(|| rng.range(0.008, 0.025)),
            flicker: (rng.unit() < 0.5).then(|| (rng.range(0.02, 0.08), rng.range(1.0, 4.0), rng.range(0.0, 2.0 * PI))),
            distractor: (rng.unit() < 0.4).then(|| {
                let leftwards = rng.unit() < 0.5;
                Distractor {
                    x0: if leftwards { WORLD_W + 0.1 } else { -0.1 },
                    speed: rng.range(0.6, 1.6) * if leftwards { -1.0 } else { 1.0 },
                    height: rng.range(0.3, 0.42),
                    rgb: [rng.range(40.0, 160.0), rng.range(40.0, 120.0), rng.range(60.0, 170.0)],
                }
            }),
            jpeg_quality: rng.range(35.0, 92.0) as u8,
            ..Self::plain()
        };
        if set == LookSet::Reserved {
            // Another camera, room and kit: drawn from ranges the tuned look never takes.
            look.offset = (sign(rng) * rng.range(0.05, 0.09), sign(rng) * rng.range(0.035, 0.06));
            look.zoom = if rng.unit() < 0.5 { rng.range(0.86, 0.93) } else { rng.range(1.07, 1.14) };
            look.tilt = sign(rng) * rng.range(2.5, 5.0) * PI / 180.0;
            look.brightness = if rng.unit() < 0.5 { rng.range(0.55, 0.72) } else { rng.range(1.22, 1.35) };
            let warm = rng.unit() < 0.5;
            look.tint = if warm { [1.12, 1.0, 0.85] } else { [0.88, 0.98, 1.14] };
            look.wall =
                [[rng.range(130.0, 160.0), rng.range(150.0, 175.0), rng.range(170.0, 200.0)], [100.0, 110.0, 125.0]];
            look.floor = [rng.range(60.0, 85.0), rng.range(60.0, 80.0), rng.range(55.0, 75.0)];
            look.aspect = if rng.unit() < 0.5 { rng.range(0.78, 0.88) } else { rng.range(1.15, 1.3) };
            look.size = rng.range(0.85, 0.95) + if rng.unit() < 0.5 { 0.0 } else { 0.25 };
            for _ in 0..2 + (rng.unit() * 3.0) as usize {
                let (w, h) = (rng.range(0.08, 0.2), rng.range(0.12, 0.4));
                let rgb = [rng.range(50.0, 200.0), rng.range(50.0, 200.0), rng.range(50.0, 200.0)];
                look.clutter.push(rect(rng.range(0.0, WORLD_W), FLOOR_Y - h / 2.0, w, h, rgb));
            }
        }
        look
    }
}

/// World: x in [0, WORLD_W], y in [0, 1], y down; floor below FLOOR_Y.
const WORLD_W: f32 = 4.0 / 3.0;
const FLOOR_Y: f32 = 0.8;

#[derive(Debug, Clone, Copy)]
enum Shape {
    /// Centre, size, angle, colour.
    Rect {
        cx: f32,
        cy: f32,
        w: f32,
        h: f32,
        angle: f32,
        rgb: [f32; 3],
    },
    Disc {
        cx: f32,
        cy: f32,
        r: f32,
        rgb: [f32; 3],
    },
}

fn rect(cx: f32, cy: f32, w: f32, h: f32, rgb: [f32; 3]) -> Shape {
    Shape::Rect { cx, cy, w, h, angle: 0.0, rgb }
}

/// A bar from `a` to `b`.
fn link(a: (f32, f32), b: (f32, f32), thick: f32, rgb: [f32; 3]) -> Shape {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    Shape::Rect {
        cx: (a.0 + b.0) / 2.0,
        cy: (a.1 + b.1) / 2.0,
        w: (dx * dx + dy * dy).sqrt() + thick,
        h: thick,
        angle: dy.atan2(dx),
        rgb,
    }
}

impl Shape {
    fn contains(&self, x: f32, y: f32) -> Option<[f32; 3]> {
        match *self {
            Shape::Rect { cx, cy, w, h, angle, rgb } => {
                let (s, c) = angle.sin_cos();
                let (dx, dy) = (x - cx, y - cy);
                let (u, v) = (dx * c + dy * s, -dx * s + dy * c);
                (u.abs() <= w / 2.0 && v.abs() <= h / 2.0).then_some(rgb)
            }
            Shape::Disc { cx, cy, r, rgb } => ((x - cx).powi(2) + (y - cy).powi(2) <= r * r).then_some(rgb),
        }
    }
}

fn smoothstep(x: f32) -> f32 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

fn lerp(a: (f32, f32), b: (f32, f32), s: f32) -> (f32, f32) {
    (a.0 + (b.0 - a.0) * s, a.1 + (b.1 - a.1) * s)
}

/// A carried object's path: from `a` to `b` with a lift, progress `s` in [0, 1].
fn carry(a: (f32, f32), b: (f32, f32), s: f32) -> (f32, f32) {
    let p = lerp(a, b, s);
    (p.0, p.1 - 0.22 * (PI * s).sin())
}

/// A falling object: from `from` at fall start down to resting on the floor.
fn fall(from: (f32, f32), since: f32, half_height: f32) -> (f32, f32) {
    let y = from.1 + 6.0 * since * since;
    (from.0 + 0.1 * since, y.min(FLOOR_Y - half_height + 0.06))
}

fn shade(rgb: [f32; 3], look: &Look) -> [f32; 3] {
    [(rgb[0] + look.colour_shift[0]), (rgb[1] + look.colour_shift[1]), (rgb[2] + look.colour_shift[2])]
}

/// A robot arm on a pedestal at `base`, reaching `tool`.
fn arm(shapes: &mut Vec<Shape>, base: (f32, f32), tool: (f32, f32)) {
    let grey = [90.0, 95.0, 105.0];
    shapes.push(rect(base.0, base.1 + 0.04, 0.1, 0.08, [60.0, 60.0, 70.0]));
    let mid = ((base.0 + tool.0) / 2.0, base.1.min(tool.1) - 0.18);
    shapes.push(link(base, mid, 0.035, [230.0, 140.0, 30.0]));
    shapes.push(link(mid, (tool.0, tool.1 - 0.03), 0.028, [230.0, 140.0, 30.0]));
    shapes.push(Shape::Disc { cx: mid.0, cy: mid.1, r: 0.025, rgb: grey });
    shapes.push(rect(tool.0, tool.1 - 0.02, 0.05, 0.02, grey));
}

/// A three-walled box: its open side is a dark band on top (open side up) or at the bottom.
/// `aspect` widens it (the look's object shapes); its height, and so where it rests, stays `side`.
fn open_box(shapes: &mut Vec<Shape>, c: (f32, f32), side: f32, aspect: f32, open_up: bool, rgb: [f32; 3]) {
    shapes.push(rect(c.0, c.1, side * aspect, side, rgb));
    let band = if open_up { c.1 - side * 0.38 } else { c.1 + side * 0.38 };
    shapes.push(rect(c.0, band, side * aspect * 0.8, side * 0.22, [40.0, 28.0, 18.0]));
}

fn conveyor(shapes: &mut Vec<Shape>, x0: f32, x1: f32, y: f32, t: f32) {
    shapes.push(rect((x0 + x1) / 2.0, y + 0.03, x1 - x0, 0.06, [55.0, 55.0, 60.0]));
    let pitch = 0.06;
    let mut x = x0 + (t * 0.3) % pitch;
    while x < x1 {
        shapes.push(rect(x, y + 0.03, 0.012, 0.05, [95.0, 95.0, 100.0]));
        x += pitch;
    }
    for leg in [x0 + 0.03, x1 - 0.03] {
        shapes.push(rect(leg, (y + FLOOR_Y) / 2.0 + 0.03, 0.02, FLOOR_Y - y, [70.0, 70.0, 75.0]));
    }
}

fn scene(op: &str, scenario: &str, t: f32, look: &Look) -> Vec<Shape> {
    let mut s = Vec::new();
    let k = look.size;
    match op {
        "palletizing" => {
            conveyor(&mut s, 0.04, 0.46, 0.62, t);
            let pallet = (1.08, 0.72);
            s.push(rect(pallet.0, pallet.1 + 0.03, 0.34, 0.05, shade([150.0, 110.0, 60.0], look)));
            let station_x = if scenario == "misplaced_station" { 0.86 } else { 0.64 };
            s.push(rect(station_x, 0.76, 0.12, 0.03, [40.0, 120.0, 60.0]));
            s.push(rect(station_x - 0.05, 0.69, 0.025, 0.14, [40.0, 120.0, 60.0]));
            let side = if scenario == "irregular_box_size" { 0.22 } else { 0.13 } * k;
            let pick = (0.38, 0.62 - side / 2.0);
            let place = (pallet.0, pallet.1 - side / 2.0);
            let open_up = scenario == "box_upside_down" || scenario == "misplaced_station";
            let colour = shade([185.0, 140.0, 90.0], look);
            // 0..0.15 the box rides the conveyor to the pick point; then it is carried.
            let arrive = smoothstep(t / 0.15);
            let s_move = smoothstep((t - 0.18) / 0.55);
            let (boxc, tool) = match scenario {
                "misplaced_station" => {
                    // The robot takes the box to where the station should be and lets go: it falls.
                    let to = (0.64, 0.70 - side / 2.0);
                    if t < 0.55 {
                        let p = if t < 0.18 {
                            (0.1 + (pick.0 - 0.1) * arrive, pick.1)
                        } else {
                            carry(pick, to, smoothstep((t - 0.18) / 0.37))
                        };
                        (p, p)
                    } else {
                        (fall(to, t - 0.55, side / 2.0), (to.0, to.1 - 0.08))
                    }
                }
                "gripper_failure" if s_move > 0.5 => {
                    let at = carry(pick, place, 0.5);
                    let since = t - (0.18 + 0.55 * 0.5);
                    (fall(at, since.max(0.0), side / 2.0), carry(pick, place, s_move))
                }
                "joint_limit" => {
                    let p = if t < 0.18 {
                        (0.1 + (pick.0 - 0.1) * arrive, pick.1)
                    } else {
                        carry(pick, place, s_move.min(0.45))
                    };
                    (p, p)
                }
                _ => {
                    let p = if t < 0.18 { (0.1 + (pick.0 - 0.1) * arrive, pick.1) } else { carry(pick, place, s_move) };
                    let tool = if t > 0.8 { lerp(place, (0.7, 0.4), smoothstep((t - 0.8) / 0.2)) } else { p };
                    (p, tool)
                }
            };
            let tool = if t < 0.18 { lerp((0.7, 0.4), pick, smoothstep(t / 0.18)) } else { tool };
            arm(&mut s, (0.72, 0.16), (tool.0, tool.1 - side / 2.0));
            open_box(&mut s, boxc, side, look.aspect, open_up, colour);
        }
        "moma_transport" => {
            let x = 0.15 + 0.9 * smoothstep((t - 0.05) / 0.85);
            let base_y = 0.7;
            let platform = [50.0, 70.0, 150.0];
            s.push(rect(x, base_y, 0.32, 0.07, shade(platform, look)));
            for w in [-0.11, 0.11] {
                s.push(Shape::Disc { cx: x + w, cy: base_y + 0.05, r: 0.035, rgb: [25.0, 25.0, 25.0] });
            }
            s.push(rect(x + 0.12, base_y - 0.07, 0.03, 0.08, [200.0, 200.0, 210.0]));
            let b = 0.1 * k;
            let colours = [[190.0, 150.0, 95.0], [170.0, 120.0, 80.0], [200.0, 170.0, 110.0]];
            // Slide of the upper boxes, backwards (left) as the base accelerates right.
            let slide = smoothstep((t - 0.1) / 0.25);
            for (i, rgb) in colours.iter().enumerate() {
                let mut bx = x - 0.06;
                let by = base_y - 0.035 - b / 2.0 - i as f32 * b;
                match (scenario, i) {
                    ("stack_shifted", 1) => bx -= 0.05 * slide,
                    ("stack_shifted", 2) => bx -= 0.1 * slide,
                    ("stack_fallen", 2) if t > 0.3 => {
                        // Left behind where it slid off.
                        let off = (0.15 + 0.9 * smoothstep(0.25 / 0.85) - 0.24, by);
                        let p = fall(off, t - 0.3, b / 2.0);
                        s.push(rect(p.0, p.1, b * look.aspect, b, shade(*rgb, look)));
                        continue;
                    }
                    ("stack_fallen", 2) => bx -= 0.18 * slide,
                    _ => {}
                }
                s.push(rect(bx, by, b * look.aspect, b, shade(*rgb, look)));
            }
        }
        "depalletizing" => {
            conveyor(&mut s, 0.8, 1.3, 0.6, t);
            let pallet = (0.25, 0.75);
            s.push(rect(pallet.0, pallet.1, 0.34, 0.05, [150.0, 110.0, 60.0]));
            let b = 0.13 * k;
            let wrap = shade([215.0, 225.0, 235.0], look);
            let card = shade([185.0, 140.0, 90.0], look);
            let rows = [
                (0.17, pallet.1 - 0.025 - b / 2.0),
                (0.33, pallet.1 - 0.025 - b / 2.0),
                (0.17, pallet.1 - 0.025 - 1.5 * b),
            ];
            for (i, (px, py)) in rows.iter().enumerate() {
                s.push(rect(*px, *py, b * 0.95 * look.aspect, b * 0.95, if i == 1 { wrap } else { card }));
            }
            // The picked package: top right of the stack.
            let pick = (0.33, pallet.1 - 0.025 - 1.5 * b);
            let drop_at = (0.95, 0.6 - b / 2.0);
            let s_move = smoothstep((t - 0.15) / 0.5);
            let home = (0.7, 0.35);
            let (pkg, tool) = match scenario {
                "failed_pick" => {
                    let tool =
                        if t < 0.15 { lerp(home, pick, smoothstep(t / 0.15)) } else { carry(pick, drop_at, s_move) };
                    (pick, tool)
                }
                "loose_grasp" if s_move > 0.45 => {
                    let at = carry(pick, drop_at, 0.45);
                    (fall(at, t - (0.15 + 0.5 * 0.45), b / 2.0), carry(pick, drop_at, s_move))
                }
                _ if t < 0.15 => (pick, lerp(home, pick, smoothstep(t / 0.15))),
                _ if t < 0.65 => {
                    let p = carry(pick, drop_at, s_move);
                    (p, p)
                }
                _ => ((drop_at.0 + (t - 0.65) * 0.8, drop_at.1), lerp(drop_at, home, smoothstep((t - 0.65) / 0.3))),
            };
            arm(&mut s, (0.62, 0.14), (tool.0, tool.1 - b / 2.0));
            s.push(rect(pkg.0, pkg.1, b * 0.95 * look.aspect, b * 0.95, wrap));
        }
        "moma_traverse" => {
            for i in 0..4 {
                let x = 0.15 + i as f32 * 0.33;
                s.push(rect(x, 0.35, 0.22, 0.5, [120.0, 90.0, 60.0]));
                for shelf in 0..3 {
                    s.push(rect(x, 0.18 + shelf as f32 * 0.15, 0.2, 0.015, [80.0, 60.0, 40.0]));
                }
            }
            s.push(rect(0.1, 0.86, 0.05, 0.02, [40.0, 170.0, 60.0]));
            s.push(rect(1.15, 0.86, 0.05, 0.02, [200.0, 40.0, 40.0]));
            let goal = 1.15;
            let mut x = 0.12 + (goal - 0.12) * smoothstep(t / 0.9);
            if scenario == "unmapped_obstacle" {
                let crate_x = 0.72;
                s.push(rect(crate_x, 0.72, 0.16 * k, 0.16 * k, shade([230.0, 160.0, 30.0], look)));
                x = x.min(crate_x - 0.08 * k - 0.16);
            }
            s.push(rect(x, 0.75, 0.3, 0.09, shade([50.0, 70.0, 150.0], look)));
            for w in [-0.1, 0.1] {
                s.push(Shape::Disc { cx: x + w, cy: 0.8, r: 0.035, rgb: [25.0, 25.0, 25.0] });
            }
            s.push(rect(x + 0.07, 0.66, 0.035, 0.1, [200.0, 200.0, 210.0]));
        }
        _ => {
            // assembly
            s.push(rect(0.3, 0.74, 0.36, 0.05, [70.0, 70.0, 80.0]));
            let shift = if scenario == "fixture_shifted" { (0.13, 0.0) } else { (0.0, 0.0) };
            let fixture = (0.98 + shift.0, 0.74);
            s.push(rect(fixture.0, fixture.1, 0.36, 0.05, [150.0, 150.0, 160.0]));
            let slots: Vec<(f32, f32)> = (0..3).map(|i| (0.86 + i as f32 * 0.12, 0.705)).collect();
            for slot in &slots {
                s.push(rect(slot.0 + shift.0, slot.1 + 0.01, 0.06, 0.02, [30.0, 30.0, 35.0]));
            }
            let colours = [[200.0, 50.0, 50.0], [50.0, 160.0, 60.0], [60.0, 90.0, 200.0]];
            let mut tool = (0.65, 0.35);
            for (i, rgb) in colours.iter().enumerate() {
                let from = (0.18 + i as f32 * 0.12, 0.69);
                let to = (slots[i].0, 0.69);
                let (start, end) = (0.05 + i as f32 * 0.3, 0.3 + i as f32 * 0.3);
                let u = smoothstep((t - start) / (end - start));
                let p = if t < start { from } else { carry(from, to, u) };
                if t >= start && t < end {
                    tool = p;
                }
                s.push(Shape::Disc { cx: p.0, cy: p.1, r: 0.042 * k, rgb: shade(*rgb, look) });
            }
            arm(&mut s, (0.62, 0.14), (tool.0, tool.1 - 0.03));
        }
    }
    s
}

/// The scene through the look's camera, without noise or gain: linear RGB per pixel, row by row.
fn render_clean(shapes: &[Shape], look: &Look, width: u32, height: u32) -> Vec<[f32; 3]> {
    let scale = height as f32; // world y in [0, 1] spans the image height
    let (s, c) = look.tilt.sin_cos();
    let centre = (WORLD_W / 2.0, 0.5);
    let mut out = Vec::with_capacity((width * height) as usize);
    for py in 0..height {
        for px in 0..width {
            // Pixel -> world through the inverse camera (offset, zoom, tilt about the centre).
            let (u, v) = (px as f32 / scale - centre.0 - look.offset.0, py as f32 / scale - centre.1 - look.offset.1);
            let (u, v) = ((u * c + v * s) / look.zoom, (-u * s + v * c) / look.zoom);
            let (x, y) = (u + centre.0, v + centre.1);
            let mut rgb = if y < FLOOR_Y {
                let k = (y / FLOOR_Y).clamp(0.0, 1.0);
                std::array::from_fn(|ch| look.wall[0][ch] + (look.wall[1][ch] - look.wall[0][ch]) * k)
            } else {
                let f = look.floor;
                [f[0] - 30.0 * (y - FLOOR_Y), f[1], f[2]]
            };
            for shape in shapes {
                if let Some(col) = shape.contains(x, y) {
                    rgb = col;
                }
            }
            if let Some([ox, oy, ow, oh]) = look.occluder {
                if x >= ox && x <= ox + ow && y >= oy && y <= oy + oh {
                    rgb = [45.0, 45.0, 50.0];
                }
            }
            out.push(rgb);
        }
    }
    out
}

/// The sensor: gain (brightness, tint, flicker) and noise on a clean render.
fn expose(clean: &[[f32; 3]], look: &Look, gain: f32, width: u32, height: u32, rng: &mut Rng) -> RgbImage {
    let mut img = RgbImage::new(width, height);
    for (i, rgb) in clean.iter().enumerate() {
        let noise = (rng.unit() + rng.unit() - 1.0) * look.noise * 1.7;
        let px: [u8; 3] = std::array::from_fn(|ch| {
            (rgb[ch] * look.brightness * gain * look.tint[ch] + noise).clamp(0.0, 255.0) as u8
        });
        img.put_pixel(i as u32 % width, i as u32 / width, Rgb(px));
    }
    img
}

/// What the camera sees at real time `t`: clutter and the passer-by behind, then the scenario's scene on its clock.
fn shapes_at(op: &str, scenario: &ScenarioSpec, t: f32, look: &Look) -> Vec<Shape> {
    let mut shapes = look.clutter.clone();
    if let Some(d) = look.distractor {
        let x = d.x0 + d.speed * t;
        let top = FLOOR_Y - d.height;
        shapes.push(rect(x, top + 0.06 + (d.height - 0.06) / 2.0, 0.07, d.height - 0.06, d.rgb));
        shapes.push(Shape::Disc { cx: x, cy: top + 0.035, r: 0.035, rgb: [200.0, 160.0, 130.0] });
    }
    let (name, clock) = match scenario.timing {
        Timing::Scene => (scenario.name, t),
        Timing::Warp(w) => ("normal", w.apply(t)),
    };
    shapes.extend(scene(op, name, clock, look));
    shapes
}

/// The frames of one recording (`n` over one cycle, with the look's phase, jitter, blur and flicker) and the JPEG
/// quality to store them at.
fn recording(
    op: &str,
    scenario: &ScenarioSpec,
    n: u32,
    (width, height): (u32, u32),
    set: LookSet,
    rng: &mut Rng,
) -> (Vec<RgbImage>, u8) {
    let look = Look::draw(rng, set);
    let frames = (0..n)
        .map(|i| {
            let step = 1.0 / (n.max(2) - 1) as f32;
            let t = (i as f32 * step + look.phase + rng.range(-0.5, 0.5) * look.jitter * step).clamp(0.0, 1.0);
            let clean = match look.blur {
                None => render_clean(&shapes_at(op, scenario, t, &look), &look, width, height),
                Some(e) => {
                    let subs: Vec<Vec<[f32; 3]>> = [t - e, t, t + e]
                        .iter()
                        .map(|&ts| {
                            render_clean(&shapes_at(op, scenario, ts.clamp(0.0, 1.0), &look), &look, width, height)
                        })
                        .collect();
                    (0..subs[0].len())
                        .map(|p| std::array::from_fn(|ch| (subs[0][p][ch] + subs[1][p][ch] + subs[2][p][ch]) / 3.0))
                        .collect()
                }
            };
            let gain = look
                .flicker
                .map_or(1.0, |(a, cycles, phase)| 1.0 + a * (2.0 * PI * cycles * i as f32 / n as f32 + phase).sin());
            expose(&clean, &look, gain, width, height, rng)
        })
        .collect();
    (frames, look.jpeg_quality)
}

fn write_jpeg(img: &RgbImage, quality: u8, path: &Path) -> Result<()> {
    let bytes =
        failrag_method::files::encode_jpeg(img, quality).with_context(|| format!("encoding {}", path.display()))?;
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// A rate as a folder name (`0.05hz`, `2.5hz`).
pub fn rate_folder(rate_hz: f32) -> String {
    format!("{}hz", rate_hz)
}

/// The ground truth of `scenario` for `template` (a JSON object of failure objects).
fn ground_truth(template: &serde_json::Value, scenario: &ScenarioSpec) -> Result<serde_json::Value> {
    let objects = template.as_object().context("template is not a JSON object")?;
    let mut gt = serde_json::Map::new();
    for name in objects.keys() {
        let fault = scenario.faults.iter().find(|(o, _)| o == name);
        let value = match fault {
            Some((_, sub)) => json!({"status": "anomalous", "sub_failure": sub, "reason": scenario.reason}),
            None if name == failrag_vlm::OVERALL => {
                json!({"status": "normal", "sub_failure": "none", "reason": scenario.reason})
            }
            None => json!({"status": "normal", "sub_failure": "none", "reason": "As expected."}),
        };
        gt.insert(name.clone(), value);
    }
    Ok(serde_json::Value::Object(gt))
}

/// Counts of what was written.
#[derive(Debug, Default)]
pub struct SynthSummary {
    pub operations: usize,
    pub scenarios: usize,
    pub instances: usize,
    pub frames: usize,
    pub replay_windows: usize,
}

/// Writes `out/dataset/` (the layout `index build` and `eval` read) and `out/replay/<operation>/` (fresh recordings
/// for the bridge, one window per scenario at the operation's fastest generated rate, with `windows.json`).
/// `progress(done, total)` after each recording.
pub fn generate(options: &SynthOptions, out: &Path, mut progress: impl FnMut(usize, usize)) -> Result<SynthSummary> {
    if options.instances == 0 || !(1..=5).contains(&options.gradations) {
        bail!("--instances must be at least 1 and --gradations 1..=5");
    }
    if options.width < 16 || options.height < 12 || options.width > 1920 || options.height > 1080 {
        bail!("frame size {}x{}: use 16x12 up to 1920x1080", options.width, options.height);
    }
    let config: AgentConfig = toml::from_str(PAPER_OPERATIONS_TOML).context("the compiled-in paper-operations.toml")?;
    let chosen: Vec<&OperationSpec> = if options.operations.is_empty() {
        OPERATIONS.iter().collect()
    } else {
        options
            .operations
            .iter()
            .map(|name| {
                OPERATIONS.iter().find(|o| o.name == name).with_context(|| {
                    let all: Vec<&str> = OPERATIONS.iter().map(|o| o.name).collect();
                    format!("unknown operation {name:?}; the paper's are {}", all.join(", "))
                })
            })
            .collect::<Result<_>>()?
    };
    let dataset = out.join("dataset");
    let size = (options.width, options.height);
    // The reserved look draws from streams of its own: fresh recordings, not the tuned ones re-dressed.
    let stream = |name: &str| match options.look {
        LookSet::Tuned => name.to_string(),
        LookSet::Reserved => format!("reserved/{name}"),
    };
    let total: usize = chosen.iter().map(|o| o.scenarios.len() * (options.gradations * options.instances + 1)).sum();
    let mut done = 0;
    let mut summary = SynthSummary::default();
    for op in &chosen {
        let op_config =
            config.operations.get(op.name).with_context(|| format!("{} is not in paper-operations.toml", op.name))?;
        let template_json = op_config.template_json().with_context(|| format!("{} has no template", op.name))?;
        let template: serde_json::Value = serde_json::from_str(&template_json)?;
        let op_dir = dataset.join(op.name);
        std::fs::create_dir_all(&op_dir).with_context(|| format!("creating {}", op_dir.display()))?;
        std::fs::write(op_dir.join("template.json"), serde_json::to_vec_pretty(&template)?)?;
        std::fs::write(op_dir.join("prompt.txt"), &op_config.prompt)?;
        let mut toml = String::from(
            "# Generated by failrag-agent dataset synth: the paper's gradations, N = 5, 10, 15, 20, 25 over 5 rates.\n",
        );
        toml.push_str(&format!("frames_per_window = {}\n[frames_per_rate]\n", FRAMES_PER_GRADATION[0]));
        for (g, rate) in op.rates_hz.iter().take(options.gradations).enumerate() {
            toml.push_str(&format!("{:?} = {}\n", rate_folder(*rate), FRAMES_PER_GRADATION[g]));
        }
        std::fs::write(op_dir.join("operation.toml"), toml)?;
        let mut replay_windows = Vec::new();
        let fastest = options.gradations - 1;
        let replay_dir = out.join("replay").join(op.name);
        std::fs::create_dir_all(&replay_dir)?;
        for scenario in op.scenarios {
            let sc_dir = op_dir.join(scenario.name);
            std::fs::create_dir_all(&sc_dir)?;
            let gt = ground_truth(&template, scenario)?;
            std::fs::write(sc_dir.join("ground_truth.json"), serde_json::to_vec_pretty(&gt)?)?;
            for (g, rate) in op.rates_hz.iter().take(options.gradations).enumerate() {
                let n = FRAMES_PER_GRADATION[g];
                for i in 0..options.instances {
                    let dir = sc_dir.join(rate_folder(*rate)).join(format!("i{i}"));
                    std::fs::create_dir_all(&dir)?;
                    let mut rng = Rng::stream(options.seed, &stream(&format!("{}/{}/{g}/{i}", op.name, scenario.name)));
                    let (frames, quality) = recording(op.name, scenario, n, size, options.look, &mut rng);
                    for (f, img) in frames.iter().enumerate() {
                        write_jpeg(img, quality, &dir.join(format!("frame-{f:02}.jpg")))?;
                        summary.frames += 1;
                    }
                    summary.instances += 1;
                    done += 1;
                    progress(done, total);
                }
            }
            // A fresh recording for the bridge, from a stream no dataset instance uses.
            let mut rng = Rng::stream(options.seed, &stream(&format!("replay/{}/{}", op.name, scenario.name)));
            let n = FRAMES_PER_GRADATION[fastest];
            let w = replay_windows.len();
            let (frames, quality) = recording(op.name, scenario, n, size, options.look, &mut rng);
            for (f, img) in frames.iter().enumerate() {
                write_jpeg(img, quality, &replay_dir.join(format!("w{w:02}-f{f:02}.jpg")))?;
            }
            replay_windows.push(scenario.name);
            done += 1;
            progress(done, total);
        }
        let replay = json!({
            "operation": op.name,
            "rate_hz": op.rates_hz[fastest],
            "frames_per_window": FRAMES_PER_GRADATION[fastest],
            "windows": replay_windows,
        });
        std::fs::write(replay_dir.join("windows.json"), serde_json::to_vec_pretty(&replay)?)?;
        summary.replay_windows += replay_windows.len();
        summary.operations += 1;
        summary.scenarios += op.scenarios.len();
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_scenario_names_objects_and_sub_failures_of_its_template() {
        let config: AgentConfig = toml::from_str(PAPER_OPERATIONS_TOML).expect("example parses");
        assert_eq!(config.operations.len(), OPERATIONS.len(), "the example config has the paper's five operations");
        for op in &OPERATIONS {
            let oc = config.operations.get(op.name).expect("operation in the example");
            assert!(!oc.prompt.trim().is_empty(), "{}: prompt", op.name);
            assert!(config.cameras.iter().any(|c| c.operation == op.name), "{}: a camera", op.name);
            let json = oc.template_json().expect("template");
            let template = failrag_vlm::AnswerTemplate::parse(&json).expect("template parses");
            let value: serde_json::Value = serde_json::from_str(&json).expect("json");
            for scenario in op.scenarios {
                let gt = ground_truth(&value, scenario).expect("ground truth");
                template
                    .parse_ground_truth(&gt.to_string())
                    .unwrap_or_else(|e| panic!("{}/{}: {e}", op.name, scenario.name));
                for (object, sub) in scenario.faults {
                    let options = value[object]["sub_failure"].as_str().expect("sub_failure options");
                    assert!(
                        options.split('|').any(|o| o.trim() == *sub),
                        "{}/{}: {object}.{sub} not in {options}",
                        op.name,
                        scenario.name
                    );
                }
            }
        }
        let paper: Vec<usize> =
            OPERATIONS.iter().map(|o| o.scenarios.iter().filter(|s| s.timing == Timing::Scene).count()).collect();
        assert_eq!(paper, [6, 3, 3, 2, 2], "Table I's variations");
        for op in &OPERATIONS {
            assert!(op.scenarios.iter().any(|s| s.timing != Timing::Scene), "{}: a time-only scenario", op.name);
        }
    }

    #[test]
    fn recordings_are_deterministic_and_instances_differ() {
        let normal = &OPERATIONS[0].scenarios[0];
        let frames = |stream: &str, set: LookSet| {
            recording("palletizing", normal, 5, (64, 48), set, &mut Rng::stream(7, stream)).0
        };
        assert_eq!(frames("a", LookSet::Tuned), frames("a", LookSet::Tuned), "same seed and name, same pixels");
        assert_ne!(frames("a", LookSet::Tuned), frames("b", LookSet::Tuned), "another instance looks different");
        assert_ne!(frames("a", LookSet::Tuned), frames("a", LookSet::Reserved), "another look");
        let f = frames("a", LookSet::Tuned);
        assert_ne!(f[0], f[4], "the cycle moves");
    }

    /// Pixels of `a` and `b` that differ by more than 40 levels in some channel.
    fn differing(a: &[[f32; 3]], b: &[[f32; 3]]) -> usize {
        a.iter().zip(b).filter(|(p, q)| (0..3).any(|c| (p[c] - q[c]).abs() > 40.0)).count()
    }

    /// The scene without variation, 128×96, averaged over 4×4 cells: what a frame shows, with the sub-pixel edge
    /// flicker of rendering a moving shape averaged away.
    fn clean(op: &str, scenario: &ScenarioSpec, t: f32) -> Vec<[f32; 3]> {
        let (w, h) = (128, 96);
        let px = render_clean(&shapes_at(op, scenario, t, &Look::plain()), &Look::plain(), w, h);
        let mut cells = vec![[0.0f32; 3]; (w / 4 * h / 4) as usize];
        for (i, p) in px.iter().enumerate() {
            let (x, y) = (i as u32 % w / 4, i as u32 / w / 4);
            let cell = &mut cells[(y * (w / 4) + x) as usize];
            for c in 0..3 {
                cell[c] += p[c] / 16.0;
            }
        }
        cells
    }

    #[test]
    fn scenarios_end_differently() {
        // Without any variation, the last frames of Table I's scenarios of each operation differ.
        for op in &OPERATIONS {
            let paper: Vec<&ScenarioSpec> = op.scenarios.iter().filter(|s| s.timing == Timing::Scene).collect();
            let ends: Vec<Vec<[f32; 3]>> = paper.iter().map(|s| clean(op.name, s, 1.0)).collect();
            for i in 0..ends.len() {
                for j in i + 1..ends.len() {
                    assert!(
                        differing(&ends[i], &ends[j]) > 0,
                        "{}: {} and {} end alike",
                        op.name,
                        paper[i].name,
                        paper[j].name
                    );
                }
            }
        }
    }

    /// A time-only scenario shows nothing a normal cycle does not: every frame of it has a frame of the normal cycle
    /// (rendered on a fine grid of times) that differs from it by no more than a normal frame half a grid step off
    /// differs from the grid (the sampling noise), plus one cell — while its sequence differs from the normal one. Checked against a scenario of Table I, which has frames no normal
    /// one comes near, so the measure can tell.
    #[test]
    fn every_frame_of_a_time_only_scenario_has_a_normal_lookalike() {
        const GRID: usize = 250;
        const N: u32 = 10;
        for op in &OPERATIONS {
            let normal = &op.scenarios[0];
            let grid: Vec<Vec<[f32; 3]>> = (0..=GRID).map(|i| clean(op.name, normal, i as f32 / GRID as f32)).collect();
            let nearest = |frame: &[[f32; 3]]| grid.iter().map(|g| differing(frame, g)).min().unwrap_or(usize::MAX);
            // The sampling noise: normal frames half a grid step off the grid, against the grid.
            let noise = (0..GRID)
                .step_by(5)
                .map(|i| nearest(&clean(op.name, normal, (i as f32 + 0.5) / GRID as f32)))
                .max()
                .unwrap_or(0);
            let bound = noise + 1;
            let times: Vec<f32> = (0..N).map(|i| i as f32 / (N - 1) as f32).collect();
            let normal_frames: Vec<Vec<[f32; 3]>> = times.iter().map(|&t| clean(op.name, normal, t)).collect();
            for scenario in op.scenarios.iter().filter(|s| s.timing != Timing::Scene) {
                let frames: Vec<Vec<[f32; 3]>> = times.iter().map(|&t| clean(op.name, scenario, t)).collect();
                for (i, f) in frames.iter().enumerate() {
                    let d = nearest(f);
                    assert!(
                        d <= bound,
                        "{}/{} frame {i}: {d} pixels from every normal frame (noise {noise})",
                        op.name,
                        scenario.name
                    );
                }
                let unlike = frames.iter().zip(&normal_frames).map(|(a, b)| differing(a, b)).max().unwrap_or(0);
                assert!(
                    unlike > 2 * bound,
                    "{}/{}: its sequence is the normal one ({unlike} pixels at most)",
                    op.name,
                    scenario.name
                );
            }
            // The contrast: a Table I failure with a frame of its own.
            let own = op.scenarios.iter().find(|s| s.timing == Timing::Scene && s.name != "normal").expect("a failure");
            let farthest = times.iter().map(|&t| nearest(&clean(op.name, own, t))).max().unwrap_or(0);
            assert!(
                farthest > bound,
                "{}/{}: every frame has a normal lookalike ({farthest} ≤ {bound})",
                op.name,
                own.name
            );
        }
    }

    /// The clock of a time-only scenario stays in the cycle and is what its name says.
    #[test]
    fn the_disturbed_clocks_pause_slow_down_and_retry() {
        let pause = Warp::Pause { at: 0.3, len: 0.2 };
        let round = |x: f32| (x * 100.0).round() / 100.0;
        let p: Vec<f32> = [0.2, 0.4, 0.6, 1.0].iter().map(|&t| round(pause.apply(t))).collect();
        assert_eq!(p, [0.2, 0.3, 0.4, 0.8]);
        assert_eq!(Warp::Slow { factor: 0.5 }.apply(1.0), 0.5);
        let retry = Warp::Retry { at: 0.2, back: 0.1 };
        let r: Vec<f32> =
            [0.1, 0.25, 0.3, 0.35, 0.5].iter().map(|&t| (retry.apply(t) * 100.0).round() / 100.0).collect();
        assert_eq!(r, [0.1, 0.15, 0.1, 0.15, 0.3]);
        for w in [pause, retry, Warp::Slow { factor: 0.6 }] {
            assert!((0..=100).all(|i| (0.0..=1.0).contains(&w.apply(i as f32 / 100.0))));
        }
    }

    /// The reserved look's camera, light and room lie outside the tuned look's ranges.
    #[test]
    fn the_reserved_look_is_drawn_from_ranges_the_tuned_look_never_takes() {
        for i in 0..50 {
            let tuned = Look::draw(&mut Rng::stream(3, &format!("t{i}")), LookSet::Tuned);
            let reserved = Look::draw(&mut Rng::stream(3, &format!("t{i}")), LookSet::Reserved);
            assert!(tuned.offset.0.abs() <= 0.04 && reserved.offset.0.abs() >= 0.05);
            assert!((0.94..=1.06).contains(&tuned.zoom) && !(0.93..1.07).contains(&reserved.zoom));
            assert!(tuned.tilt.abs() <= 2.0 * PI / 180.0 && reserved.tilt.abs() >= 2.5 * PI / 180.0);
            assert!(tuned.clutter.is_empty() && reserved.clutter.len() >= 2);
            assert!(tuned.aspect == 1.0 && (reserved.aspect - 1.0).abs() >= 0.12);
            assert!((35..=92).contains(&tuned.jpeg_quality));
        }
        assert_eq!(LookSet::parse("reserved"), Some(LookSet::Reserved));
        assert_eq!(LookSet::parse("tuned").map(LookSet::name), Some("tuned"));
    }
}
