//! Seeing an agent: one greedy episode of a policy on a built-in environment, drawn frame by
//! frame ([`crate::frame`], Gymnasium's pictures) and written as an animated GIF (`gif`, image-rs's
//! encoder; the frames hold a handful of flat colours, so they are stored exactly, with one
//! shared palette, not quantised).

use std::path::Path;

use crate::frame::{self, Frame};
use crate::{RenderError, Result};
use herd_core::Env;
use herd_core::env::vec_env::{Actions, VecEnv};
use herd_core::policy::{ActBatch, Behaviour, Exploration};
use rand::SeedableRng;

/// Gymnasium's `metadata["render_fps"]` of each drawable environment.
fn fps(env_id: &str) -> u32 {
    match env_id {
        "CartPole-v1" => 50,
        "Acrobot-v1" => 15,
        _ => 30,
    }
}

/// The frames of one greedy episode of `policy` on `env_id` from `seed` (the episode `herd
/// eval --seed SEED` counts first), and its return. The frame before every step, and the last
/// state of the episode.
pub fn record_episode(policy: &Behaviour, env_id: &str, seed: u64) -> Result<(f64, Vec<Frame>)> {
    if frame::canvas(env_id).is_none() {
        return Err(RenderError::Unsupported(env_id.to_string()));
    }
    let mut venv = VecEnv::make(env_id, 1, seed, 1)?;
    if venv.obs_dim() != policy.obs_dim() {
        return Err(RenderError::Episode(format!(
            "the policy expects {} observation values, {env_id} has {}",
            policy.obs_dim(),
            venv.obs_dim()
        )));
    }
    let continuous = venv.action_space().is_continuous();
    let limit = herd_core::make(env_id, 0)?.max_episode_steps().unwrap_or(10_000) as usize;
    let mut rng = rand::rngs::SmallRng::seed_from_u64(seed);
    let mut act = ActBatch::default();
    let mut frames = Vec::new();
    for _ in 0..limit {
        frames.push(frame::render(env_id, &venv.env(0).state())?);
        policy.act(venv.obs(), &Exploration::Greedy, &mut rng, &mut act)?;
        if continuous {
            venv.step(Actions::Continuous(&act.continuous))?;
        } else {
            venv.step(Actions::Discrete(&act.discrete))?;
        }
        if let Some(e) = venv.completed_episodes().first() {
            return Ok((e.episode_return, frames));
        }
    }
    Err(RenderError::Episode(format!("the episode did not end within {limit} steps")))
}

/// Writes `frames` as a looping GIF at `env_id`'s frame rate.
pub fn write_gif(path: &Path, frames: &[Frame], env_id: &str) -> Result<()> {
    let werr = |detail: String| RenderError::Write { path: path.display().to_string(), detail };
    let Some(first) = frames.first() else { return Err(werr("no frames to write".into())) };
    let (w, h) = (first.width, first.height);
    let (Ok(w16), Ok(h16)) = (u16::try_from(w), u16::try_from(h)) else {
        return Err(werr(format!("{w} × {h} is too large for a GIF")));
    };
    // One palette for every frame: the distinct colours, when there are at most 256.
    let mut palette: Vec<[u8; 3]> = Vec::new();
    let mut index = std::collections::HashMap::<[u8; 3], u8>::new();
    let mut exact = true;
    'frames: for f in frames {
        for p in f.rgb.chunks_exact(3) {
            let c = [p[0], p[1], p[2]];
            if let std::collections::hash_map::Entry::Vacant(slot) = index.entry(c) {
                if palette.len() == 256 {
                    exact = false;
                    break 'frames;
                }
                slot.insert(palette.len() as u8);
                palette.push(c);
            }
        }
    }
    let file = std::fs::File::create(path).map_err(|e| werr(e.to_string()))?;
    let flat: Vec<u8> = palette.iter().flatten().copied().collect();
    let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), w16, h16, if exact { &flat } else { &[] })
        .map_err(|e| werr(e.to_string()))?;
    enc.set_repeat(gif::Repeat::Infinite).map_err(|e| werr(e.to_string()))?;
    let delay = (100 / fps(env_id)).max(1) as u16;
    for f in frames {
        let mut g = if exact {
            let pixels: Vec<u8> = f.rgb.chunks_exact(3).map(|p| index[&[p[0], p[1], p[2]]]).collect();
            gif::Frame { width: w16, height: h16, buffer: pixels.into(), ..gif::Frame::default() }
        } else {
            gif::Frame::from_rgb_speed(w16, h16, &f.rgb, 10)
        };
        g.delay = delay;
        enc.write_frame(&g).map_err(|e| werr(e.to_string()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gif_decodes_to_the_frames_written() {
        let frames: Vec<Frame> = (0..5)
            .map(|i| {
                frame::render("CartPole-v1", &[0.2 * f64::from(i) - 0.4, 0.0, 0.05 * f64::from(i), 0.0])
                    .unwrap()
            })
            .collect();
        let path = std::env::temp_dir().join(format!("herd-video-test-{}.gif", std::process::id()));
        write_gif(&path, &frames, "CartPole-v1").unwrap();
        let mut opts = gif::DecodeOptions::new();
        opts.set_color_output(gif::ColorOutput::RGBA);
        let mut dec = opts.read_info(std::fs::File::open(&path).unwrap()).unwrap();
        let mut n = 0;
        while let Some(f) = dec.read_next_frame().unwrap() {
            assert_eq!((u32::from(f.width), u32::from(f.height)), (600, 400));
            assert_eq!(f.delay, 2, "50 frames a second");
            let rgb: Vec<u8> = f.buffer.chunks_exact(4).flat_map(|p| [p[0], p[1], p[2]]).collect();
            assert_eq!(rgb, frames[n].rgb, "frame {n} is stored exactly");
            n += 1;
        }
        assert_eq!(n, 5);
        let _ = std::fs::remove_file(&path);
    }
}
