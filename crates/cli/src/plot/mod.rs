//! `herd plot RUN_DIR… [--out FILE.png|svg] [--x steps|seconds]`: learning curves of run
//! directories. Runs with the same config but for the seed are one group, drawn as one panel:
//! the seeds' curves, their interquartile mean and its 95 % bootstrap band ([`curves`]), and
//! the periodic evaluations where the runs have them; several groups are several panels
//! ([`render`]).

pub(crate) mod curves;
pub(crate) mod render;

use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::Args;
use curves::{Run, XAxis, aggregate, expand_run_dirs, read_run};
use render::{Landmarks, Panel, Size};

use crate::bench::stats::BootstrapParams;

/// `herd plot`'s arguments.
#[derive(Debug, Args)]
pub(crate) struct PlotArgs {
    /// Run directories, or folders of run directories (`herd bench learning --keep-runs DIR`).
    #[arg(required = true, value_name = "RUN_DIR")]
    pub runs: Vec<PathBuf>,
    /// The image to write: `.svg` for SVG, anything else PNG.
    #[arg(long, default_value = "learning-curves.png")]
    pub out: PathBuf,
    /// The x axis: environment steps or wall seconds.
    #[arg(long, default_value = "steps", value_parser = ["steps", "seconds"])]
    pub x: String,
    /// Image width in pixels (per panel column: 640 each by default).
    #[arg(long)]
    pub width: Option<u32>,
    /// Image height in pixels (per panel row: 420 each by default).
    #[arg(long)]
    pub height: Option<u32>,
    /// Grid points of the aggregate curves.
    #[arg(long, default_value_t = 200)]
    pub points: usize,
}

/// Reads the runs, groups them, and draws the image; returns the panels' titles and landmarks.
pub(crate) fn plot_main(args: PlotArgs) -> Result<Vec<(String, Landmarks)>> {
    let x = if args.x == "seconds" { XAxis::Seconds } else { XAxis::Steps };
    let dirs = expand_run_dirs(&args.runs)?;
    let mut groups: Vec<Vec<Run>> = Vec::new();
    for dir in &dirs {
        let run = read_run(dir, x)?;
        let key = without_seed(&run);
        match groups.iter_mut().find(|g| without_seed(&g[0]) == key) {
            Some(g) => g.push(run),
            None => groups.push(vec![run]),
        }
    }
    if groups.iter().all(|g| g.iter().all(|r| r.train.x.is_empty())) {
        bail!("no finished episode in any of {} run(s): nothing to plot", dirs.len());
    }
    let params = BootstrapParams::default();
    let mut panels = Vec::new();
    for group in &groups {
        let c = &group[0].config;
        let mut title = format!("{} · {}", c.env_id, c.algo.name());
        if c.algo == herd_learner::config::Algo::Ppo {
            title.push_str(&format!(" ({:?})", c.ppo().mode).to_lowercase());
        }
        let same = panels.iter().filter(|p: &&Panel| p.title.starts_with(&title)).count();
        if same > 0 {
            title.push_str(&format!(" #{}", same + 1));
        }
        let train: Vec<&curves::Curve> = group.iter().map(|r| &r.train).collect();
        let eval: Vec<&curves::Curve> = group.iter().map(|r| &r.eval).filter(|c| !c.x.is_empty()).collect();
        panels.push(Panel {
            title,
            seeds: group.iter().map(|r| r.train.clone()).collect(),
            train: aggregate(&train, args.points, &params),
            eval: aggregate(&eval, args.points, &params),
            threshold: c.env.solve_threshold,
        });
    }
    let cols = panels.len().clamp(1, 3) as u32;
    let rows = panels.len().div_ceil(cols as usize) as u32;
    let size = Size { width: args.width.unwrap_or(640 * cols), height: args.height.unwrap_or(420 * rows) };
    let landmarks = render::render(&args.out, &panels, x, size)?;
    println!(
        "{}: {} panel(s) from {} run(s): {}",
        args.out.display(),
        panels.len(),
        dirs.len(),
        panels.iter().map(|p| format!("{} ({} runs)", p.title, p.seeds.len())).collect::<Vec<_>>().join(", ")
    );
    Ok(panels.into_iter().map(|p| p.title).zip(landmarks).collect())
}

/// A run's config with the seed (and what only names the run) blanked: runs equal under it
/// are seeds of one experiment.
fn without_seed(run: &Run) -> herd_learner::config::TrainConfig {
    let mut c = run.config.clone();
    c.seed = 0;
    c
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes a fake run directory: the preset's resolved config with `seed`, and a metrics.csv
    /// whose return climbs linearly with the steps.
    fn fake_run(root: &std::path::Path, name: &str, seed: u64, slope: f64) -> PathBuf {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let preset = herd_learner::config::Preset::get("cartpole-impala").unwrap();
        let cfg = herd_learner::config::TrainConfig::parse(preset.text, &[format!("seed={seed}")]).unwrap();
        std::fs::write(dir.join("config.toml"), cfg.to_toml().unwrap()).unwrap();
        let mut csv = String::from("wall_seconds,env_steps,mean_return_last20\n0.1,0,NaN\n");
        for i in 1..=100 {
            csv.push_str(&format!("{},{},{}\n", i as f64 * 0.1, i * 1000, slope * i as f64));
        }
        std::fs::write(dir.join("metrics.csv"), csv).unwrap();
        dir
    }

    #[test]
    fn the_png_has_the_iqm_line_where_the_data_puts_it() {
        let root = std::env::temp_dir().join(format!("herd-plot-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        // Three seeds with slopes 2, 3, 4: the IQM of three values drops none (n / 4 = 0), so
        // the aggregate is the mean, 3 per 1000 steps.
        for (i, slope) in [2.0, 3.0, 4.0].into_iter().enumerate() {
            fake_run(&root, &format!("seed{i}"), i as u64 + 1, slope);
        }
        let out = root.join("curves.png");
        let args = PlotArgs {
            runs: vec![root.clone()],
            out: out.clone(),
            x: "steps".into(),
            width: None,
            height: None,
            points: 100,
        };
        let panels = plot_main(args).unwrap();
        assert_eq!(panels.len(), 1, "three seeds of one config are one panel");
        assert_eq!(panels[0].0, "CartPole-v1 · impala");
        let img = image::open(&out).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (640, 420));
        let landmarks = &panels[0].1;
        assert_eq!(landmarks.len(), 100);
        let mut prev: Option<(i32, i32)> = None;
        for &(x, y, px, py) in landmarks {
            assert!((y - 3.0 * x / 1000.0).abs() < 1e-9, "IQM at {x} is {y}");
            // The line is drawn (tab10 blue, 3 px wide) at the point's pixel.
            let blue = (-1..=1).any(|dx| {
                (-1..=1).any(|dy| {
                    let p = img.get_pixel((px + dx) as u32, (py + dy) as u32).0;
                    p == [31, 119, 180]
                })
            });
            assert!(blue, "no line at ({px}, {py}) for ({x}, {y})");
            // Up and to the right: larger x further right, larger return higher up.
            if let Some((qx, qy)) = prev {
                assert!(px >= qx && py <= qy, "({qx}, {qy}) then ({px}, {py})");
            }
            prev = Some((px, py));
        }
        // Text is drawn with the compiled-in font: the title row has dark pixels.
        let dark_in_title = (0..640)
            .flat_map(|x| (0..45).map(move |y| (x, y)))
            .filter(|&(x, y)| img.get_pixel(x, y).0[0] < 100)
            .count();
        assert!(dark_in_title > 50, "no title text ({dark_in_title} dark pixels)");

        // SVG: the same panel, with the title as text.
        let svg = root.join("curves.svg");
        let args = PlotArgs {
            runs: vec![root.clone()],
            out: svg.clone(),
            x: "seconds".into(),
            width: None,
            height: None,
            points: 20,
        };
        plot_main(args).unwrap();
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(
            text.starts_with("<svg")
                && text.contains("CartPole-v1 · impala")
                && text.contains("wall seconds")
        );
        let _ = std::fs::remove_dir_all(&root);
    }
}
