//! `herd health`: a `grpc.health.v1.Health/Check` client for container health checks.
//!
//! A `scratch` image has no shell and no `grpc_health_probe`, so the image's `HEALTHCHECK`
//! (and anything else that wants a yes/no answer, a Kubernetes `exec` probe behind TLS for
//! instance) runs this. It exits 0 when the learner answers `SERVING` and 1 otherwise, with
//! one line on stderr that says why (cannot connect, timed out, the status it got).

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use herd_wire::ConnectOptions;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};

/// `herd health`'s arguments.
#[derive(Debug, clap::Args)]
pub(crate) struct HealthArgs {
    /// The learner's URL (https:// with --tls-ca).
    #[arg(long, env = "HERD_HEALTH_ADDR", default_value = "http://127.0.0.1:50051")]
    pub addr: String,
    /// PEM CA certificate that signed the learner's certificate (TLS).
    #[arg(long)]
    pub tls_ca: Option<PathBuf>,
    /// The name to verify the learner's certificate against, when the URL's host is not in
    /// it (a container checking itself on 127.0.0.1 with a certificate for `learner`).
    #[arg(long)]
    pub tls_domain: Option<String>,
    /// The service to ask about; "" is the server as a whole.
    #[arg(long, default_value = "")]
    pub service: String,
    /// Give up after this many seconds (connecting and the call together).
    #[arg(long, default_value_t = 5.0)]
    pub timeout_seconds: f64,
}

/// Asks the learner at `args.addr` for its serving status; `Ok` only for `SERVING`.
pub(crate) fn check(args: &HealthArgs) -> Result<()> {
    let timeout = Duration::try_from_secs_f64(args.timeout_seconds)
        .with_context(|| format!("--timeout-seconds {}: not a duration", args.timeout_seconds))?;
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let opts = ConnectOptions {
        url: args.addr.clone(),
        tls_ca: args.tls_ca.clone(),
        tls_domain: args.tls_domain.clone(),
        connect_timeout: Some(timeout),
        request_timeout: Some(timeout),
        ..Default::default()
    };
    let status = rt.block_on(async {
        let call = async {
            let channel = herd_wire::connect::channel(&opts).await.context("cannot connect")?;
            let reply = HealthClient::new(channel)
                .check(HealthCheckRequest { service: args.service.clone() })
                .await
                .context("Health/Check failed")?;
            Ok::<_, anyhow::Error>(reply.into_inner().status)
        };
        match tokio::time::timeout(timeout, call).await {
            Ok(r) => r,
            Err(_) => bail!("no answer within {timeout:?}"),
        }
    })?;
    match ServingStatus::try_from(status) {
        Ok(ServingStatus::Serving) => Ok(()),
        Ok(other) => bail!("not serving: {}", other.as_str_name()),
        Err(_) => bail!("not serving: unknown status {status}"),
    }
}

/// Runs the check and returns the process exit code: 0 when `SERVING`, 1 otherwise (the
/// reason on stderr, the verdict on stdout).
pub(crate) fn health_main(args: &HealthArgs) -> i32 {
    let what = if args.service.is_empty() { String::new() } else { format!(" ({})", args.service) };
    match check(args) {
        Ok(()) => {
            println!("{}{what}: SERVING", args.addr);
            0
        }
        Err(e) => {
            eprintln!("herd health: {}{what}: {e:#}", args.addr);
            1
        }
    }
}
