//! `deploy/docker-compose.yml` for real: the `scratch` image is built from the static binaries
//! (`deploy/build-image.sh`, Dockerfile target `runtime-prebuilt`), a learner and two actors
//! come up, and training progress shows through `Status` on the published gRPC port, through
//! `/metrics` on the published metrics port, in the learner's logs and in its container health
//! check (`herd health`). Then the faults:
//!
//! 1. an actor's process is killed (`kill -9`, a crash): the learner carries on with the
//!    other actor, and the restart policy brings the actor back, which joins again;
//! 2. an actor is cut off the network (`docker network disconnect`) and connected again: it
//!    notices the dead connection, retries, joins again, and training never stops;
//! 3. the learner crashes (`kill -9` of its process): the restart policy restarts the
//!    container, which resumes from its newest checkpoint on the named volume with the same
//!    run id, and the actors reconnect by themselves; then the learner container is restarted
//!    (`docker restart`: SIGTERM, final checkpoint) and resumes with nothing lost.
//!
//! Image, Compose project and volume have names of their own and are removed at the end, on
//! failure too. Skipped (with `SKIPPED:` and the reason) without a Docker Engine and Compose.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;
mod deploy_support;
use deploy_support::*;

use std::process::Command;
use std::time::{Duration, Instant};

use herd_wire::pb;

const TEST: &str = "deploy_compose";

/// The image, removed when dropped.
struct Image(String);

impl Drop for Image {
    fn drop(&mut self) {
        let _ = try_run(Command::new("docker").args(["rmi", "-f", &self.0]));
    }
}

/// A Compose project on `deploy/docker-compose.yml`, taken down (containers, network, volume)
/// when dropped; on a failure its logs are printed first.
struct Cluster {
    compose: Vec<String>,
    project: String,
    env: Vec<(String, String)>,
}

impl Cluster {
    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new(&self.compose[0]);
        c.args(&self.compose[1..])
            .arg("-p")
            .arg(&self.project)
            .arg("-f")
            .arg(repo().join("deploy/docker-compose.yml"))
            .args(args);
        c.envs(self.env.iter().map(|(k, v)| (k, v)));
        c
    }

    /// The container ids of a service, in a stable order.
    fn ids(&self, service: &str) -> Vec<String> {
        let mut v: Vec<String> =
            run(&mut self.cmd(&["ps", "-q", service])).lines().map(str::to_string).collect();
        v.sort();
        v
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        if std::thread::panicking()
            && let Ok(logs) = try_run(&mut self.cmd(&["logs", "--no-color", "--tail", "60"]))
        {
            eprintln!("--- compose logs (last lines per container)\n{logs}");
        }
        let _ = try_run(&mut self.cmd(&["down", "-v", "--remove-orphans", "-t", "5"]));
    }
}

fn docker(args: &[&str]) -> String {
    run(Command::new("docker").args(args)).trim().to_string()
}

fn inspect(id: &str, format: &str) -> String {
    docker(&["inspect", "-f", format, id])
}

/// Both streams of `docker logs`, where the services write (stderr).
fn logs(id: &str) -> String {
    let out = Command::new("docker").args(["logs", id]).output().unwrap();
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn count(haystack: &str, needle: &str) -> usize {
    haystack.lines().filter(|l| l.contains(needle)).count()
}

/// The learner's `Status`, or `None` while nothing answers (a fresh connection each time: the
/// published port accepts connections even while the container is down).
fn try_status(rt: &tokio::runtime::Runtime, url: &str) -> Option<pb::StatusResponse> {
    rt.block_on(async {
        let opts = herd_wire::ConnectOptions {
            url: url.to_string(),
            connect_timeout: Some(Duration::from_secs(2)),
            request_timeout: Some(Duration::from_secs(3)),
            ..Default::default()
        };
        let mut c = herd_wire::connect(&opts).await.ok()?;
        Some(c.status(pb::StatusRequest {}).await.ok()?.into_inner())
    })
}

#[test]
fn compose_cluster_trains_and_survives_faults() {
    if !succeeds(Command::new("docker").arg("info")) {
        return skip(TEST, "no Docker Engine answers `docker info`");
    }
    let Some(compose) = compose_command() else {
        return skip(TEST, "neither `docker compose` nor `docker-compose` runs");
    };
    let t_start = Instant::now();
    let bins = static_bin_dir();

    let image = Image(format!("herd-test:{}", unique("t")));
    let t = Instant::now();
    run(Command::new(repo().join("deploy/build-image.sh")).arg(&image.0).arg(&bins));
    eprintln!("[{TEST}] image {} built in {:.1?}", image.0, t.elapsed());
    assert_eq!(inspect(&image.0, "{{.Config.User}}"), "65532:65532", "the image runs as non-root");

    // The preset, made endless, with frequent checkpoints and quick keepalives so that the
    // learner also notices a cut-off actor within seconds.
    let dir = common::temp_dir("compose");
    let cfg = common::config(
        &dir,
        "total_env_steps = 1000000000\n[learner]\ncheckpoint_every_seconds = 1.0\n\
         [server]\nkeepalive_interval_seconds = 2.0\nkeepalive_timeout_seconds = 4.0\n",
    );
    let cfg_name = cfg.file_name().unwrap().to_string_lossy().into_owned();

    let (grpc_port, metrics_port) = (common::free_port(), common::free_port());
    let cluster = Cluster {
        compose,
        project: unique("herdtest"),
        env: vec![
            ("HERD_IMAGE".into(), image.0.clone()),
            ("HERD_CONFIG_DIR".into(), dir.display().to_string()),
            ("HERD_CONFIG".into(), cfg_name),
            ("HERD_PUBLISH_ADDR".into(), "127.0.0.1".into()),
            ("HERD_GRPC_PORT".into(), grpc_port.to_string()),
            ("HERD_METRICS_PORT".into(), metrics_port.to_string()),
        ],
    };
    let t = Instant::now();
    // `up` starts the actors once the learner's health check passes (depends_on: service_healthy).
    run(&mut cluster.cmd(&["up", "-d", "--scale", "actor=2"]));
    eprintln!("[{TEST}] cluster up in {:.1?}", t.elapsed());
    let learner = cluster.ids("learner").pop().expect("a learner container");
    let actors = cluster.ids("actor");
    assert_eq!(actors.len(), 2, "two actor containers");
    assert_eq!(inspect(&learner, "{{.State.Health.Status}}"), "healthy", "herd health in the scratch image");

    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let url = format!("http://127.0.0.1:{grpc_port}");
    let status = || try_status(&rt, &url);
    let s = wait_until(Duration::from_secs(60), "both actors training", || {
        status().filter(|s| s.connected_actors == 2 && s.env_steps > 30_000)
    });
    let run_id = s.run_id.clone();
    let metrics = http_get(&format!("127.0.0.1:{metrics_port}"), "/metrics").unwrap_or_default();
    assert!(
        metrics.contains("# TYPE herd_env_steps_total counter"),
        "Prometheus metrics on the published port:\n{metrics}"
    );
    wait_until(Duration::from_secs(10), "progress lines in the learner's log", || {
        (count(&logs(&learner), "progress") >= 2).then_some(())
    });

    // 1. An actor crashes: the learner carries on; the restart policy restarts the actor.
    let t = Instant::now();
    let crashed = &actors[0];
    let joined = count(&logs(&learner), "actor joined");
    let pid = inspect(crashed, "{{.State.Pid}}");
    run(Command::new("kill").args(["-9", &pid]));
    let steps = status().map(|s| s.env_steps).unwrap_or(0);
    wait_until(Duration::from_secs(60), "the crashed actor restarted by its restart policy", || {
        (inspect(crashed, "{{.RestartCount}}") != "0").then_some(())
    });
    wait_until(Duration::from_secs(60), "the restarted actor to join (a new actor id)", || {
        (count(&logs(&learner), "actor joined") > joined).then_some(())
    });
    wait_until(Duration::from_secs(60), "training on, with the restarted actor back", || {
        status().filter(|s| s.connected_actors == 2 && s.env_steps > steps + 30_000)
    });
    assert_eq!(inspect(&learner, "{{.RestartCount}}"), "0", "the learner was not disturbed");
    eprintln!("[{TEST}] actor crash and restart handled in {:.1?}", t.elapsed());

    // 2. An actor is cut off the network and reconnected.
    let t = Instant::now();
    let cut = &actors[1];
    let network = inspect(cut, "{{range $k, $v := .NetworkSettings.Networks}}{{$k}}{{end}}");
    let (failures, joins) = {
        let l = logs(cut);
        (count(&l, "learner unavailable"), count(&l, "joined"))
    };
    docker(&["network", "disconnect", &network, cut]);
    let cut_at = Instant::now();
    wait_until(Duration::from_secs(30), "the cut-off actor to notice", || {
        (count(&logs(cut), "learner unavailable") > failures).then_some(())
    });
    let noticed = cut_at.elapsed();
    let steps = status().map(|s| s.env_steps).unwrap_or(0);
    wait_until(Duration::from_secs(30), "the learner to drop the cut-off actor and train on", || {
        status().filter(|s| s.connected_actors == 1 && s.env_steps > steps + 20_000)
    });
    docker(&["network", "connect", &network, cut]);
    let restored_at = Instant::now();
    wait_until(Duration::from_secs(40), "the actor to join again", || {
        (count(&logs(cut), "joined") > joins).then_some(())
    });
    let rejoined = restored_at.elapsed();
    let steps = status().map(|s| s.env_steps).unwrap_or(0);
    wait_until(Duration::from_secs(30), "both actors training again", || {
        status().filter(|s| s.connected_actors == 2 && s.env_steps > steps + 30_000)
    });
    eprintln!(
        "[{TEST}] network cut: noticed after {noticed:.1?}, joined again {rejoined:.1?} after the \
         reconnect; {:.1?} in all",
        t.elapsed()
    );

    // 3a. The learner crashes (`kill -9`): its restart policy restarts the container, which
    // resumes from its newest periodic checkpoint on the volume; the actors reconnect.
    let t = Instant::now();
    let before = status().expect("status before the crash");
    let pid = inspect(&learner, "{{.State.Pid}}");
    run(Command::new("kill").args(["-9", &pid]));
    let after = wait_until(Duration::from_secs(60), "the learner restarted by its restart policy", || {
        status().filter(|s| s.run_id == run_id && inspect(&learner, "{{.RestartCount}}") == "1")
    });
    // kill -9 loses the updates since the last checkpoint (one a second here), not the run.
    assert!(
        after.env_steps > 0 && after.env_steps + 2_000_000 > before.env_steps,
        "resumed at {} steps; {} before the crash",
        after.env_steps,
        before.env_steps
    );
    assert_eq!(count(&logs(&learner), "resumed"), 1, "the learner logs its resume");
    wait_until(Duration::from_secs(60), "the actors to reconnect by themselves", || {
        status().filter(|s| s.connected_actors == 2 && s.env_steps > after.env_steps + 30_000)
    });
    eprintln!(
        "[{TEST}] learner crash: resumed at {} steps (was {}), actors back; {:.1?}",
        after.env_steps,
        before.env_steps,
        t.elapsed()
    );

    // 3b. `docker restart` (SIGTERM: a final checkpoint, then exit): nothing is lost.
    let t = Instant::now();
    let before = status().expect("status before the restart");
    docker(&["restart", "-t", "30", &learner]);
    let after = wait_until(Duration::from_secs(60), "the restarted learner to answer", status);
    assert_eq!(after.run_id, run_id, "a resumed run keeps its id");
    assert!(
        after.env_steps >= before.env_steps && after.updates >= before.updates,
        "resumed at {} steps / {} updates; before the restart: {} / {}",
        after.env_steps,
        after.updates,
        before.env_steps,
        before.updates
    );
    assert_eq!(count(&logs(&learner), "resumed"), 2, "the learner logs its second resume");
    // A learner stopped by a signal currently tells its actors that the run is finished, and
    // they exit 0 (deploy/README.md, "Restarting the learner"); `up` starts them again. Where
    // they are still running, this changes nothing.
    run(&mut cluster.cmd(&["up", "-d", "--scale", "actor=2"]));
    wait_until(Duration::from_secs(60), "the actors to train with the restarted learner", || {
        status().filter(|s| s.connected_actors == 2 && s.env_steps > after.env_steps + 30_000)
    });
    eprintln!(
        "[{TEST}] learner restart: resumed at {} steps (was {}), actors back; {:.1?}",
        after.env_steps,
        before.env_steps,
        t.elapsed()
    );

    drop(cluster);
    drop(image);
    let _ = std::fs::remove_dir_all(&dir);
    eprintln!("[{TEST}] passed in {:.1?}", t_start.elapsed());
}
