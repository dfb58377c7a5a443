//! RGB frames of the built-in environments, drawn from their physics state
//! ([`herd_core::Env::state`]) the way Gymnasium's `render_mode="rgb_array"` draws them with
//! pygame (`gymnasium/envs/classic_control/*.py`, `render`): the same canvas sizes, scales,
//! shapes and colours, so a frame of herd's CartPole looks like Gymnasium's.
//!
//! Gymnasium draws with y pointing up and flips the surface at the end; here every point goes
//! through `flip` instead. Shapes are drawn with `plotters` onto an RGB buffer.

use std::f64::consts::PI;

use plotters::prelude::*;

use crate::{RenderError, Result};

/// One RGB frame, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// `width × height × 3` bytes.
    pub rgb: Vec<u8>,
}

/// The canvas of `env_id` (Gymnasium's `screen_width × screen_height`), or `None` for an
/// environment herd cannot draw.
pub fn canvas(env_id: &str) -> Option<(u32, u32)> {
    match drawn_as(env_id) {
        "CartPole-v1" | "MountainCar-v0" | "MountainCarContinuous-v0" => Some((600, 400)),
        "Acrobot-v1" | "Pendulum-v1" => Some((500, 500)),
        _ => None,
    }
}

/// The id whose picture `env_id` has: the velocity-masked variants look like their twins
/// (their state is the twin's whole state; only the observation is masked).
fn drawn_as(env_id: &str) -> &str {
    match env_id {
        "CartPoleNoVel-v1" => "CartPole-v1",
        "PendulumNoVel-v1" => "Pendulum-v1",
        other => other,
    }
}

/// Draws the frame of `env_id` in `state`.
pub fn render(env_id: &str, state: &[f64]) -> Result<Frame> {
    let Some((w, h)) = canvas(env_id) else { return Err(RenderError::Unsupported(env_id.to_string())) };
    let mut rgb = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        let c = Canvas { area: &root, h: f64::from(h) };
        match drawn_as(env_id) {
            "CartPole-v1" => cartpole(&c, state)?,
            "Acrobot-v1" => acrobot(&c, state)?,
            "MountainCar-v0" => mountain_car(&c, state, -1.2, 0.6, 0.5)?,
            "MountainCarContinuous-v0" => mountain_car(&c, state, -1.2, 0.6, 0.45)?,
            "Pendulum-v1" => pendulum(&c, state)?,
            _ => unreachable!("canvas() knows the same ids"),
        }
        root.present().map_err(draw_err)?;
    }
    Ok(Frame { width: w, height: h, rgb })
}

/// Gymnasium's drawing calls, in its y-up coordinates.
struct Canvas<'a, 'b> {
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    h: f64,
}

impl Canvas<'_, '_> {
    fn flip(&self, (x, y): (f64, f64)) -> (i32, i32) {
        (x.round() as i32, (self.h - y).round() as i32)
    }

    /// `gfxdraw.filled_polygon`.
    fn polygon(&self, points: &[(f64, f64)], colour: RGBColor) -> Result<()> {
        let pts: Vec<(i32, i32)> = points.iter().map(|&p| self.flip(p)).collect();
        self.area.draw(&Polygon::new(pts, colour.filled())).map_err(draw_err)
    }

    /// `gfxdraw.filled_circle`.
    fn circle(&self, centre: (f64, f64), radius: f64, colour: RGBColor) -> Result<()> {
        let c = self.flip(centre);
        self.area.draw(&Circle::new(c, radius.round() as i32, colour.filled())).map_err(draw_err)
    }

    /// `gfxdraw.hline` / `aalines` / `draw.line`.
    fn line(&self, points: &[(f64, f64)], colour: RGBColor, width: u32) -> Result<()> {
        let pts: Vec<(i32, i32)> = points.iter().map(|&p| self.flip(p)).collect();
        self.area.draw(&PathElement::new(pts, colour.stroke_width(width))).map_err(draw_err)
    }
}

fn draw_err(e: impl std::fmt::Display) -> RenderError {
    RenderError::Draw(e.to_string())
}

/// `pygame.math.Vector2(p).rotate_rad(angle)`.
fn rotate((x, y): (f64, f64), angle: f64) -> (f64, f64) {
    let (s, c) = angle.sin_cos();
    (x * c - y * s, x * s + y * c)
}

fn rect_rotated(l: f64, r: f64, t: f64, b: f64, angle: f64, (dx, dy): (f64, f64)) -> Vec<(f64, f64)> {
    [(l, b), (l, t), (r, t), (r, b)]
        .into_iter()
        .map(|p| {
            let (x, y) = rotate(p, angle);
            (x + dx, y + dy)
        })
        .collect()
}

fn need(state: &[f64], n: usize, env: &'static str) -> Result<()> {
    if state.len() < n {
        return Err(RenderError::State { env, got: state.len(), want: n });
    }
    Ok(())
}

/// `CartPoleEnv.render`.
fn cartpole(c: &Canvas<'_, '_>, s: &[f64]) -> Result<()> {
    need(s, 4, "CartPole-v1")?;
    let (width, x_threshold, length) = (600.0, 2.4, 0.5);
    let scale = width / (x_threshold * 2.0);
    let (polewidth, polelen) = (10.0, scale * (2.0 * length));
    let (cartwidth, cartheight) = (50.0, 30.0);
    let (l, r, t, b) = (-cartwidth / 2.0, cartwidth / 2.0, cartheight / 2.0, -cartheight / 2.0);
    let axleoffset = cartheight / 4.0;
    let cartx = s[0] * scale + width / 2.0;
    let carty = 100.0;
    c.polygon(&rect_rotated(l, r, t, b, 0.0, (cartx, carty)), RGBColor(0, 0, 0))?;
    let (l, r, t, b) = (-polewidth / 2.0, polewidth / 2.0, polelen - polewidth / 2.0, -polewidth / 2.0);
    c.polygon(&rect_rotated(l, r, t, b, -s[2], (cartx, carty + axleoffset)), RGBColor(202, 152, 101))?;
    c.circle((cartx, carty + axleoffset), polewidth / 2.0, RGBColor(129, 132, 203))?;
    c.line(&[(0.0, carty), (width, carty)], RGBColor(0, 0, 0), 1)
}

/// `AcrobotEnv.render`.
fn acrobot(c: &Canvas<'_, '_>, s: &[f64]) -> Result<()> {
    need(s, 4, "Acrobot-v1")?;
    let (l1, l2) = (1.0, 1.0);
    let bound = l1 + l2 + 0.2;
    let scale = 500.0 / (bound * 2.0);
    let offset = 500.0 / 2.0;
    let p1 = (-l1 * s[0].cos() * scale, l1 * s[0].sin() * scale);
    let p2 = (p1.0 - l2 * (s[0] + s[1]).cos() * scale, p1.1 + l2 * (s[0] + s[1]).sin() * scale);
    // Gymnasium swaps the coordinates: xys = [[0, 0], p1, p2][:, ::-1].
    let xys = [(0.0, 0.0), (p1.1, p1.0), (p2.1, p2.0)];
    let thetas = [s[0] - PI / 2.0, s[0] + s[1] - PI / 2.0];
    let lens = [l1 * scale, l2 * scale];
    c.line(
        &[(-2.2 * scale + offset, scale + offset), (2.2 * scale + offset, scale + offset)],
        RGBColor(0, 0, 0),
        1,
    )?;
    for i in 0..2 {
        let (x, y) = (xys[i].0 + offset, xys[i].1 + offset);
        let (l, r, t, b) = (0.0, lens[i], 0.1 * scale, -0.1 * scale);
        c.polygon(&rect_rotated(l, r, t, b, thetas[i], (x, y)), RGBColor(0, 204, 204))?;
        c.circle((x, y), 0.1 * scale, RGBColor(204, 204, 0))?;
    }
    Ok(())
}

/// `MountainCarEnv.render` (and `Continuous_MountainCarEnv.render`, the same picture).
fn mountain_car(c: &Canvas<'_, '_>, s: &[f64], min: f64, max: f64, goal: f64) -> Result<()> {
    need(s, 2, "MountainCar")?;
    let height = |x: f64| (3.0 * x).sin() * 0.45 + 0.55;
    let scale = 600.0 / (max - min);
    let (carwidth, carheight) = (40.0, 20.0);
    let track: Vec<(f64, f64)> = (0..100)
        .map(|i| {
            let x = min + (max - min) * f64::from(i) / 99.0;
            ((x - min) * scale, height(x) * scale)
        })
        .collect();
    c.line(&track, RGBColor(0, 0, 0), 1)?;
    let pos = s[0];
    let clearance = 10.0;
    let (l, r, t, b) = (-carwidth / 2.0, carwidth / 2.0, carheight, 0.0);
    let angle = (3.0 * pos).cos();
    let at = ((pos - min) * scale, clearance + height(pos) * scale);
    c.polygon(&rect_rotated(l, r, t, b, angle, at), RGBColor(0, 0, 0))?;
    for wx in [carwidth / 4.0, -carwidth / 4.0] {
        let (x, y) = rotate((wx, 0.0), angle);
        c.circle((x + at.0, y + at.1), carheight / 2.5, RGBColor(128, 128, 128))?;
    }
    let flagx = (goal - min) * scale;
    let flagy1 = height(goal) * scale;
    let flagy2 = flagy1 + 50.0;
    c.line(&[(flagx, flagy1), (flagx, flagy2)], RGBColor(0, 0, 0), 1)?;
    c.polygon(&[(flagx, flagy2), (flagx, flagy2 - 10.0), (flagx + 25.0, flagy2 - 5.0)], RGBColor(204, 204, 0))
}

/// `PendulumEnv.render` (without the torque arrow, an image file in Gymnasium).
fn pendulum(c: &Canvas<'_, '_>, s: &[f64]) -> Result<()> {
    need(s, 2, "Pendulum-v1")?;
    let bound = 2.2;
    let scale = 500.0 / (bound * 2.0);
    let offset = 500.0 / 2.0;
    let (rod_length, rod_width) = (scale, 0.2 * scale);
    let (l, r, t, b) = (0.0, rod_length, rod_width / 2.0, -rod_width / 2.0);
    let angle = s[0] + PI / 2.0;
    let red = RGBColor(204, 77, 77);
    c.polygon(&rect_rotated(l, r, t, b, angle, (offset, offset)), red)?;
    c.circle((offset, offset), rod_width / 2.0, red)?;
    let (ex, ey) = rotate((rod_length, 0.0), angle);
    c.circle((ex + offset, ey + offset), rod_width / 2.0, red)?;
    c.circle((offset, offset), 0.05 * scale, RGBColor(0, 0, 0))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn count(f: &Frame, colour: [u8; 3]) -> usize {
        f.rgb.chunks_exact(3).filter(|p| *p == colour).count()
    }

    fn pixel(f: &Frame, x: u32, y: u32) -> [u8; 3] {
        let i = ((y * f.width + x) * 3) as usize;
        [f.rgb[i], f.rgb[i + 1], f.rgb[i + 2]]
    }

    #[test]
    fn cartpole_draws_the_cart_where_x_puts_it_and_the_pole_leaning_with_theta() {
        let f = render("CartPole-v1", &[0.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!((f.width, f.height), (600, 400));
        // The cart spans x 275..325 and y 85..115 (y up): rows 285..315; the pole covers
        // x 295..305 from the axle up.
        assert_eq!(pixel(&f, 280, 305), [0, 0, 0], "the cart's body");
        // An upright pole of 125 px above the axle (row 400 - 107.5).
        assert_eq!(pixel(&f, 300, 200), [202, 152, 101], "the pole");
        let right = render("CartPole-v1", &[1.0, 0.0, 0.0, 0.0]).unwrap();
        assert_eq!(pixel(&right, 405, 305), [0, 0, 0], "x = 1 is 125 px to the right");
        assert_eq!(pixel(&right, 280, 305), [255, 255, 255]);
        // θ > 0 leans the pole to the right (clockwise): its tip moves right.
        let lean = render("CartPole-v1", &[0.0, 0.0, 0.2, 0.0]).unwrap();
        let tip_col = |f: &Frame| (0..600).find(|&x| pixel(f, x, 190) == [202, 152, 101]);
        assert!(tip_col(&lean).unwrap() > tip_col(&f).unwrap() + 10);
    }

    #[test]
    fn every_built_in_draws_its_colours_and_moves_with_its_state() {
        let cases: [(&str, Vec<f64>, Vec<f64>, [u8; 3]); 7] = [
            ("CartPole-v1", vec![0.0; 4], vec![0.5, 0.0, 0.1, 0.0], [202, 152, 101]),
            ("Acrobot-v1", vec![0.0; 4], vec![1.0, 0.5, 0.0, 0.0], [0, 204, 204]),
            ("MountainCar-v0", vec![-0.5, 0.0], vec![0.3, 0.0], [128, 128, 128]),
            ("MountainCarContinuous-v0", vec![-0.5, 0.0], vec![0.3, 0.0], [128, 128, 128]),
            ("Pendulum-v1", vec![0.0, 0.0], vec![2.0, 0.0], [204, 77, 77]),
            ("CartPoleNoVel-v1", vec![0.0; 4], vec![0.5, 0.0, 0.1, 0.0], [202, 152, 101]),
            ("PendulumNoVel-v1", vec![0.0, 0.0], vec![2.0, 0.0], [204, 77, 77]),
        ];
        for (id, a, b, colour) in cases {
            let (fa, fb) = (render(id, &a).unwrap(), render(id, &b).unwrap());
            assert!(count(&fa, colour) > 100, "{id}: its colour {colour:?} is missing");
            assert_ne!(fa.rgb, fb.rgb, "{id}: the frame does not follow the state");
        }
        assert!(render("Catch-v0", &[]).unwrap_err().to_string().contains("draws no frames"));
    }
}
