//! Stick-figure previews: an animated GIF and a 6-frame PNG filmstrip of one or two persons,
//! seen from a 3/4 view above a floor grid, each person in its own colour with its caption.

use std::borrow::Cow;
use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

use anyhow::{bail, Context, Result};
use glam::DVec3;

use super::font;
use super::skeleton::{Pose, HEAD, NUM_JOINTS, PARENTS};

const BG: u8 = 0;
const GRID: u8 = 1;
const TEXT: u8 = 2;
const SHADOW: u8 = 3;
/// Palette entries of person k: main colour at 4 + 2k, its lighter shade (left limbs) at 5 + 2k.
const PERSON_BASE: u8 = 4;
/// The same pair for a person held fixed rather than generated ([`Scene::given`]).
const MUTED_BASE: u8 = 12;

const PALETTE: [[u8; 3]; 16] = [
    [250, 250, 246],
    [214, 214, 208],
    [35, 35, 40],
    [196, 196, 190],
    [28, 90, 190],
    [120, 165, 235],
    [214, 78, 22],
    [245, 162, 110],
    [40, 150, 70],
    [140, 210, 150],
    [150, 60, 170],
    [205, 150, 220],
    [120, 120, 126],
    [168, 168, 172],
    [0, 0, 0],
    [0, 0, 0],
];
pub const MAX_PERSONS: usize = 4;

/// Colour names matching the palette, for captions.
pub const COLOUR_NAMES: [&str; MAX_PERSONS] = ["blue", "orange", "green", "purple"];

const FPS: f64 = 20.0;

/// Joints on a person's left side (drawn in the lighter shade).
fn is_left(j: usize) -> bool {
    matches!(j, 1 | 4 | 7 | 10 | 13 | 16 | 18 | 20)
}

pub struct Scene {
    /// Per person, joint positions per frame (all the same length).
    pub persons: Vec<Vec<Pose>>,
    /// One caption per person.
    pub captions: Vec<String>,
    /// A line shown under the figures (e.g. the sample id and class).
    pub title: String,
    /// A person whose motion was given, not generated: drawn in grey.
    pub given: Option<usize>,
}

impl Scene {
    /// Palette entry of person k's main colour (its lighter shade is the next).
    fn base(&self, k: usize) -> u8 {
        if self.given == Some(k) {
            MUTED_BASE
        } else {
            PERSON_BASE + 2 * (k % MAX_PERSONS) as u8
        }
    }
}

/// An orthographic 3/4 view fitted to the whole clip.
struct Camera {
    center: DVec3,
    /// Floor axes of the grid: the direction the persons are apart along, and its normal.
    across: DVec3,
    side: DVec3,
    right: DVec3,
    up: DVec3,
    toward: DVec3,
    scale: f64,
    cx: f64,
    cy: f64,
}

impl Camera {
    fn fit(scene: &Scene, w: usize, h: usize, top: usize, bottom: usize) -> Self {
        let flat = DVec3::new(1.0, 0.0, 1.0);
        let n = scene.persons.iter().map(|p| p.len()).min().unwrap_or(1);
        let all = scene.persons.iter().flatten().map(|f| f[0]);
        let center_floor = all.clone().sum::<DVec3>() / all.count() as f64 * flat;
        // Screen "across" is the floor direction along which the persons stay apart best (the
        // 10th percentile of their separation over the clip); the camera then turns 40 degrees
        // off the side view for a 3/4 view.
        let across = if scene.persons.len() >= 2 {
            let gaps: Vec<DVec3> = (0..n).map(|f| (scene.persons[1][f][0] - scene.persons[0][f][0]) * flat).collect();
            let score = |r: DVec3| {
                let mut sep: Vec<f64> = gaps.iter().map(|g| g.dot(r).abs()).collect();
                sep.sort_by(f64::total_cmp);
                sep[sep.len() / 10]
            };
            (0..36)
                .map(|k| {
                    let a = (k as f64 * 5.0).to_radians();
                    DVec3::new(a.cos(), 0.0, a.sin())
                })
                .max_by(|a, b| score(*a).total_cmp(&score(*b)))
                .unwrap_or(DVec3::X)
        } else {
            let p = &scene.persons[0][0];
            (p[2] - p[1]) * flat
        };
        let across = across.try_normalize().unwrap_or(DVec3::X);
        let side = DVec3::Y.cross(across);
        let yaw = 40f64.to_radians();
        let horiz = (side * yaw.cos() + across * yaw.sin()).normalize();
        let el = 25f64.to_radians();
        let toward = (horiz * el.cos() + DVec3::Y * el.sin()).normalize();
        let right = DVec3::Y.cross(toward).normalize();
        let up = toward.cross(right);
        let mut cam = Camera { center: center_floor, across, side, right, up, toward, scale: 1.0, cx: 0.0, cy: 0.0 };
        let (mut lo, mut hi) = (glam::DVec2::splat(f64::INFINITY), glam::DVec2::splat(f64::NEG_INFINITY));
        for p in scene.persons.iter().flatten().flatten() {
            let (x, y, _) = cam.view(*p);
            lo = lo.min(glam::DVec2::new(x, y));
            hi = hi.max(glam::DVec2::new(x, y));
        }
        let pad = 0.25;
        let span_w = (hi.x - lo.x + 2.0 * pad).max(1.0);
        let span_h = (hi.y - lo.y + 2.0 * pad).max(1.0);
        let avail_h = (h - top - bottom) as f64;
        cam.scale = (w as f64 / span_w).min(avail_h / span_h);
        cam.cx = w as f64 / 2.0 - cam.scale * (lo.x + hi.x) / 2.0;
        cam.cy = top as f64 + avail_h / 2.0 + cam.scale * (lo.y + hi.y) / 2.0;
        cam
    }

    /// View-space x (right), y (up) and depth (larger is nearer the camera).
    fn view(&self, p: DVec3) -> (f64, f64, f64) {
        let d = p - self.center;
        (d.dot(self.right), d.dot(self.up), d.dot(self.toward))
    }

    fn screen(&self, p: DVec3) -> (f64, f64) {
        let (x, y, _) = self.view(p);
        (self.cx + self.scale * x, self.cy - self.scale * y)
    }
}

struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Self {
        Self { w, h, px: vec![BG; w * h] }
    }

    fn set(&mut self, x: i64, y: i64, c: u8) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            self.px[y as usize * self.w + x as usize] = c;
        }
    }

    /// A line of half-width `r` pixels with round ends. Only a band of 2r + 1 pixels around the
    /// segment is tested along its major axis, so a wild pose with bones across the whole image
    /// still draws fast.
    fn line(&mut self, a: (f64, f64), b: (f64, f64), r: f64, c: u8) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len2 = (dx * dx + dy * dy).max(1e-12);
        let steep = dy.abs() > dx.abs();
        // Major axis u, minor axis v (x and y, swapped for steep lines).
        let (au, av, du, dv) = if steep { (a.1, a.0, dy, dx) } else { (a.0, a.1, dx, dy) };
        let (nu, nv) = if steep { (self.h as i64, self.w as i64) } else { (self.w as i64, self.h as i64) };
        let (u0, u1) = ((au.min(au + du) - r).floor() as i64, (au.max(au + du) + r).ceil() as i64);
        for u in u0.max(0)..=u1.min(nu - 1) {
            let t = if du.abs() < 1e-12 { 0.0 } else { ((u as f64 + 0.5 - au) / du).clamp(0.0, 1.0) };
            let vc = av + t * dv;
            let (v0, v1) = ((vc - 2.0 * r - 1.0).floor() as i64, (vc + 2.0 * r + 1.0).ceil() as i64);
            for v in v0.max(0)..=v1.min(nv - 1) {
                let (x, y) = if steep { (v, u) } else { (u, v) };
                let (px, py) = (x as f64 + 0.5 - a.0, y as f64 + 0.5 - a.1);
                let t = ((px * dx + py * dy) / len2).clamp(0.0, 1.0);
                let (ex, ey) = (px - t * dx, py - t * dy);
                if ex * ex + ey * ey <= r * r {
                    self.set(x, y, c);
                }
            }
        }
    }

    fn disc(&mut self, c0: (f64, f64), r: f64, c: u8) {
        self.line(c0, c0, r, c);
    }

    fn text(&mut self, x: usize, y: usize, s: &str, scale: usize, c: u8) {
        for (i, ch) in s.chars().enumerate() {
            for (col, bits) in font::glyph(ch).iter().enumerate() {
                for row in 0..8 {
                    if bits >> row & 1 == 1 {
                        for sy in 0..scale {
                            for sx in 0..scale {
                                let px = x + (i * 6 + col) * scale + sx;
                                self.set(px as i64, (y + row * scale + sy) as i64, c);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Largest text scale (1..=2) at which `s` fits in `width`.
fn fit_scale(s: &str, width: usize) -> usize {
    if font::text_width(s, 2) + 16 <= width {
        2
    } else {
        1
    }
}

fn draw_frame(cv: &mut Canvas, cam: &Camera, scene: &Scene, f: usize) {
    // Floor grid every 0.5 m around the persons, laid along the view's floor axes.
    let (mut lo, mut hi) = (glam::DVec2::splat(f64::INFINITY), glam::DVec2::splat(f64::NEG_INFINITY));
    for p in scene.persons.iter().flatten() {
        let d = p[0] - cam.center;
        let uv = glam::DVec2::new(d.dot(cam.across), d.dot(cam.side));
        lo = lo.min(uv);
        hi = hi.max(uv);
    }
    // Lines every 0.5 m, spaced wider over a floor so large that there would be more than 64.
    let mut step = 0.5;
    while (hi - lo).max_element() + 2.0 > 64.0 * step {
        step *= 2.0;
    }
    let (u0, u1) = (((lo.x - 1.0) / step).floor() as i64, ((hi.x + 1.0) / step).ceil() as i64);
    let (v0, v1) = (((lo.y - 1.0) / step).floor() as i64, ((hi.y + 1.0) / step).ceil() as i64);
    let at = |u: i64, v: i64| cam.screen(cam.center + cam.across * (u as f64 * step) + cam.side * (v as f64 * step));
    for u in u0..=u1 {
        cv.line(at(u, v0), at(u, v1), 0.5, GRID);
    }
    for v in v0..=v1 {
        cv.line(at(u0, v), at(u1, v), 0.5, GRID);
    }
    let r = (0.022 * cam.scale).clamp(1.0, 4.0);
    // Shadows on the floor first, then the persons from far to near.
    for person in &scene.persons {
        let p = &person[f.min(person.len() - 1)];
        for j in 1..NUM_JOINTS {
            let flat = |v: DVec3| DVec3::new(v.x, 0.0, v.z);
            cv.line(cam.screen(flat(p[PARENTS[j]])), cam.screen(flat(p[j])), r, SHADOW);
        }
    }
    let mut order: Vec<usize> = (0..scene.persons.len()).collect();
    let depth = |k: usize| cam.view(scene.persons[k][f.min(scene.persons[k].len() - 1)][0]).2;
    order.sort_by(|&a, &b| depth(a).total_cmp(&depth(b)));
    for k in order {
        let p = &scene.persons[k][f.min(scene.persons[k].len() - 1)];
        let base = scene.base(k);
        let mut bones: Vec<usize> = (1..NUM_JOINTS).collect();
        bones.sort_by(|&a, &b| {
            let da = cam.view(p[a] + p[PARENTS[a]]).2;
            let db = cam.view(p[b] + p[PARENTS[b]]).2;
            da.total_cmp(&db)
        });
        for j in bones {
            let c = if is_left(j) { base + 1 } else { base };
            cv.line(cam.screen(p[PARENTS[j]]), cam.screen(p[j]), r, c);
        }
        cv.disc(cam.screen(p[HEAD] + (p[HEAD] - p[12]) * 0.6), (0.09 * cam.scale).max(3.0), base);
    }
}

fn draw_captions(cv: &mut Canvas, scene: &Scene) -> usize {
    let mut y = 8;
    for (k, cap) in scene.captions.iter().enumerate() {
        let colour = if scene.given == Some(k) { "grey" } else { COLOUR_NAMES[k % MAX_PERSONS] };
        let line = format!("{} ({colour}): {cap}", k + 1);
        let s = fit_scale(&line, cv.w);
        cv.text(8, y, &line, s, scene.base(k));
        y += 10 * s;
    }
    y
}

fn validate(scene: &Scene) -> Result<()> {
    if scene.persons.is_empty() || scene.persons.len() > MAX_PERSONS {
        bail!("a preview shows 1 to {MAX_PERSONS} persons, got {}", scene.persons.len());
    }
    if scene.persons.iter().any(|p| p.is_empty()) {
        bail!("a person has no frames to show");
    }
    if scene.persons.iter().flatten().flatten().any(|v| !v.is_finite()) {
        bail!("joint positions are not finite (NaN or infinite); nothing to draw");
    }
    Ok(())
}

const GIF_W: usize = 640;
const GIF_H: usize = 480;

/// Frames of the animated preview, as palette indices.
fn gif_frames(scene: &Scene) -> Vec<Vec<u8>> {
    let frames = scene.persons.iter().map(|p| p.len()).max().unwrap_or(0);
    let top = 10 + 20 * scene.captions.len();
    let cam = Camera::fit(scene, GIF_W, GIF_H, top, 24);
    (0..frames)
        .map(|f| {
            let mut cv = Canvas::new(GIF_W, GIF_H);
            draw_frame(&mut cv, &cam, scene, f);
            draw_captions(&mut cv, scene);
            let footer = format!("{}   frame {}/{}  {:.2} s", scene.title, f + 1, frames, f as f64 / FPS);
            cv.text(8, GIF_H - 14, &footer, 1, TEXT);
            cv.px
        })
        .collect()
}

/// Writes the animated GIF (20 fps, looping).
pub fn write_gif(scene: &Scene, path: &Path) -> Result<()> {
    validate(scene)?;
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let palette: Vec<u8> = PALETTE.iter().flatten().copied().collect();
    let mut enc = gif::Encoder::new(BufWriter::new(file), GIF_W as u16, GIF_H as u16, &palette)
        .with_context(|| format!("cannot start GIF {}", path.display()))?;
    enc.set_repeat(gif::Repeat::Infinite)?;
    for px in gif_frames(scene) {
        let frame = gif::Frame {
            width: GIF_W as u16,
            height: GIF_H as u16,
            delay: (100.0 / FPS) as u16,
            buffer: Cow::Owned(px),
            ..Default::default()
        };
        enc.write_frame(&frame).with_context(|| format!("cannot write GIF {}", path.display()))?;
    }
    Ok(())
}

/// Writes a PNG of 6 evenly spaced frames (3 x 2 tiles) under the captions.
pub fn write_filmstrip(scene: &Scene, path: &Path) -> Result<()> {
    validate(scene)?;
    let (tw, th, cols, rows) = (400, 300, 3, 2);
    let head = 12 + 20 * scene.captions.len();
    let (w, h) = (tw * cols, head + th * rows + 18);
    let mut sheet = Canvas::new(w, h);
    draw_captions(&mut sheet, scene);
    let frames = scene.persons.iter().map(|p| p.len()).max().unwrap_or(1);
    let cam = Camera::fit(scene, tw, th, 16, 4);
    for k in 0..cols * rows {
        let f = if frames > 1 { k * (frames - 1) / (cols * rows - 1) } else { 0 };
        let mut tile = Canvas::new(tw, th);
        draw_frame(&mut tile, &cam, scene, f);
        tile.text(6, 4, &format!("{:.2} s", f as f64 / FPS), 1, TEXT);
        for x in 0..tw {
            tile.set(x as i64, 0, GRID);
            tile.set(x as i64, th as i64 - 1, GRID);
        }
        for y in 0..th {
            tile.set(0, y as i64, GRID);
            tile.set(tw as i64 - 1, y as i64, GRID);
        }
        let (ox, oy) = ((k % cols) * tw, head + (k / cols) * th);
        for y in 0..th {
            sheet.px[(oy + y) * w + ox..(oy + y) * w + ox + tw].copy_from_slice(&tile.px[y * tw..(y + 1) * tw]);
        }
    }
    sheet.text(8, h - 14, &scene.title, 1, TEXT);
    let rgb: Vec<u8> = sheet.px.iter().flat_map(|&i| PALETTE[i as usize]).collect();
    let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
    let mut enc = png::Encoder::new(BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().with_context(|| format!("cannot write PNG {}", path.display()))?;
    writer.write_image_data(&rgb).with_context(|| format!("cannot write PNG {}", path.display()))?;
    Ok(())
}
