//! Prometheus metrics: a registry of counters and gauges, rendered in the text exposition
//! format 0.0.4, and a minimal HTTP/1.1 server that answers `GET /metrics` with it.
//!
//! Format reference: <https://prometheus.io/docs/instrumenting/exposition_formats/> — per
//! family a `# HELP name text` line (`\` and newline escaped), a `# TYPE name counter|gauge`
//! line, then one `name{label="value",...} number` line per label set (`\`, `"` and newline
//! escaped in values; `+Inf`, `-Inf` and `NaN` spelled so). Metric names match
//! `[a-zA-Z_:][a-zA-Z0-9_:]*`, label names `[a-zA-Z_][a-zA-Z0-9_]*` and must not start with `__`.
//!
//! The server is deliberately tiny (no hyper): it reads one request head of bounded size within
//! a time limit, answers it and closes the connection, which is all a Prometheus scrape needs.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::future::Future;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::task::JoinSet;

/// Largest request head (request line and headers) the server reads; a scrape's is ~200 bytes.
const MAX_REQUEST_BYTES: usize = 8 * 1024;

/// How long a client may take to send its request head before the connection is dropped.
const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);

/// After answering, how long to wait for the client to close, and how much of its further input
/// to discard meanwhile (see [`handle_connection`]).
const LINGER_TIMEOUT: Duration = Duration::from_secs(1);
const MAX_LINGER_BYTES: usize = 64 * 1024;

/// Pause after a failed `accept` (e.g. out of file descriptors) so the loop does not spin.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(100);

/// The `Content-Type` of text exposition format 0.0.4.
const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Whether a family is a counter (only grows) or a gauge (set to any value).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    Counter,
    Gauge,
}

impl Kind {
    fn as_str(self) -> &'static str {
        match self {
            Kind::Counter => "counter",
            Kind::Gauge => "gauge",
        }
    }
}

/// One metric name: its help, its type, and a value per label set (labels sorted by name).
#[derive(Debug)]
struct Family {
    help: String,
    kind: Kind,
    series: BTreeMap<Vec<(String, String)>, f64>,
}

/// Counters and gauges shared by everything that reports metrics and by the `/metrics` server.
///
/// Cloning is cheap and every clone sees the same metrics. A family is created by its first
/// update, whose help text it keeps. Updates that break the format's rules (a bad metric or
/// label name, a counter decremented, a name used as both counter and gauge) are programming
/// errors; they are logged with `tracing::warn!` and ignored rather than failing the caller.
#[derive(Clone, Debug, Default)]
pub struct MetricsRegistry {
    families: Arc<Mutex<BTreeMap<String, Family>>>,
}

impl MetricsRegistry {
    /// An empty registry.
    pub fn new() -> Self {
        Self::default()
    }

    /// Adds `v` (finite, ≥ 0) to the counter `name` with `labels`, creating it at 0 first.
    /// By convention counter names end in `_total`, e.g. `herd_rollouts_rejected_total`.
    pub fn counter_add(&self, name: &str, help: &str, labels: &[(&str, &str)], v: f64) {
        if !(v.is_finite() && v >= 0.0) {
            tracing::warn!(metric = name, value = v, "counter increment must be finite and >= 0; ignored");
            return;
        }
        self.update(name, help, Kind::Counter, labels, |value| *value += v);
    }

    /// Sets the gauge `name` with `labels` to `v` (any value, NaN and infinities included).
    pub fn gauge_set(&self, name: &str, help: &str, labels: &[(&str, &str)], v: f64) {
        self.update(name, help, Kind::Gauge, labels, |value| *value = v);
    }

    /// All metrics in text exposition format 0.0.4, families sorted by name and series by
    /// label set, so the output is deterministic.
    pub fn render(&self) -> String {
        let families = self.lock();
        let mut out = String::new();
        for (name, family) in families.iter() {
            // Writing to a String cannot fail.
            let _ = writeln!(out, "# HELP {name} {}", escape_help(&family.help));
            let _ = writeln!(out, "# TYPE {name} {}", family.kind.as_str());
            for (labels, value) in &family.series {
                out.push_str(name);
                if !labels.is_empty() {
                    out.push('{');
                    for (i, (label, label_value)) in labels.iter().enumerate() {
                        if i > 0 {
                            out.push(',');
                        }
                        let _ = write!(out, "{label}=\"{}\"", escape_label_value(label_value));
                    }
                    out.push('}');
                }
                let _ = writeln!(out, " {}", format_value(*value));
            }
        }
        out
    }

    fn update(
        &self,
        name: &str,
        help: &str,
        kind: Kind,
        labels: &[(&str, &str)],
        apply: impl FnOnce(&mut f64),
    ) {
        if !is_metric_name(name) {
            tracing::warn!(metric = name, "invalid Prometheus metric name; update ignored");
            return;
        }
        if let Some((label, _)) = labels.iter().find(|(label, _)| !is_label_name(label)) {
            tracing::warn!(metric = name, label, "invalid Prometheus label name; update ignored");
            return;
        }
        let mut key: Vec<(String, String)> =
            labels.iter().map(|(label, value)| ((*label).to_owned(), (*value).to_owned())).collect();
        key.sort();
        if key.windows(2).any(|pair| pair[0].0 == pair[1].0) {
            tracing::warn!(metric = name, "duplicate Prometheus label name; update ignored");
            return;
        }
        let mut families = self.lock();
        let family = families.entry(name.to_owned()).or_insert_with(|| Family {
            help: help.to_owned(),
            kind,
            series: BTreeMap::new(),
        });
        if family.kind != kind {
            tracing::warn!(
                metric = name,
                registered = family.kind.as_str(),
                requested = kind.as_str(),
                "metric already registered with another type; update ignored"
            );
            return;
        }
        apply(family.series.entry(key).or_insert(0.0));
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, Family>> {
        // A panic while holding the lock leaves at worst one half-applied update of one number,
        // which is still a valid registry; keep serving it.
        self.families.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }
}

fn is_metric_name(name: &str) -> bool {
    let mut chars = name.chars();
    chars.next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_' || c == ':')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
}

fn is_label_name(name: &str) -> bool {
    let mut chars = name.chars();
    !name.starts_with("__")
        && chars.next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

fn escape_help(help: &str) -> String {
    help.replace('\\', "\\\\").replace('\n', "\\n")
}

fn escape_label_value(value: &str) -> String {
    value.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")
}

/// Rust's `Display` for `f64` is the shortest round-tripping decimal, which Prometheus parses;
/// only the non-finite values need the format's own spellings.
fn format_value(v: f64) -> String {
    if v.is_nan() {
        "NaN".to_owned()
    } else if v == f64::INFINITY {
        "+Inf".to_owned()
    } else if v == f64::NEG_INFINITY {
        "-Inf".to_owned()
    } else {
        v.to_string()
    }
}

/// Serves `registry` over HTTP on `listener` until `shutdown` completes.
///
/// `GET /metrics` (a query string is ignored) answers 200 with [`MetricsRegistry::render`];
/// `HEAD /metrics` the same headers without a body; any other path 404, any other method 405,
/// a malformed request 400, a request head over 8 KiB 431. Every response closes its
/// connection. Each connection runs in its own task and is dropped if its request head takes
/// more than 5 s; on shutdown, connections still open are aborted before this returns.
/// Errors of single connections are logged at debug level and never end the server; `accept`
/// errors are logged and retried after a short pause, so this only returns `Ok`.
pub async fn serve_metrics(
    listener: TcpListener,
    registry: MetricsRegistry,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let mut connections = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            () = &mut shutdown => break,
            // Reap finished connection tasks so the set does not grow without bound.
            Some(_) = connections.join_next(), if !connections.is_empty() => {}
            accepted = listener.accept() => match accepted {
                Ok((stream, peer)) => {
                    let registry = registry.clone();
                    connections.spawn(async move {
                        if let Err(e) = handle_connection(stream, &registry).await {
                            tracing::debug!(%peer, error = %e, "metrics connection failed");
                        }
                    });
                }
                Err(e) => {
                    tracing::warn!(error = %e, "metrics server accept failed");
                    tokio::time::sleep(ACCEPT_BACKOFF).await;
                }
            },
        }
    }
    connections.shutdown().await;
    Ok(())
}

/// Reads one request head, writes one response and closes the connection.
async fn handle_connection(mut stream: TcpStream, registry: &MetricsRegistry) -> std::io::Result<()> {
    let head = match tokio::time::timeout(REQUEST_TIMEOUT, read_request_head(&mut stream)).await {
        Ok(head) => head?,
        Err(_elapsed) => {
            return Err(std::io::Error::new(
                std::io::ErrorKind::TimedOut,
                "request head not received in time",
            ));
        }
    };
    let response = match head {
        RequestHead::Complete(head) => respond(&head, registry),
        RequestHead::TooLarge => Response::text(431, "Request Header Fields Too Large"),
        // The peer closed before finishing its request: nobody to answer.
        RequestHead::Closed => return Ok(()),
    };
    stream.write_all(&response.serialize()).await?;
    stream.shutdown().await?;
    // Lingering close: wait (bounded) for the client to close too, so input it sent past what
    // we read (an oversized head) does not make our close a reset that destroys the response.
    let mut sink = [0u8; 1024];
    let mut drained = 0;
    let _ = tokio::time::timeout(LINGER_TIMEOUT, async {
        while drained < MAX_LINGER_BYTES {
            match stream.read(&mut sink).await {
                Ok(0) | Err(_) => break,
                Ok(n) => drained += n,
            }
        }
    })
    .await;
    Ok(())
}

/// The outcome of reading a request head.
enum RequestHead {
    /// Everything up to and excluding the blank line that ends the head.
    Complete(Vec<u8>),
    /// No blank line within [`MAX_REQUEST_BYTES`].
    TooLarge,
    /// End of stream before the blank line.
    Closed,
}

/// Reads until the `\r\n\r\n` that ends a request head. Reading the whole head (not just the
/// request line) matters: closing a socket with unread input makes the kernel send a reset,
/// which can destroy the response before the client reads it.
async fn read_request_head(stream: &mut TcpStream) -> std::io::Result<RequestHead> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        let n = stream.read(&mut chunk).await?;
        if n == 0 {
            return Ok(RequestHead::Closed);
        }
        let searched_from = buf.len().saturating_sub(3);
        buf.extend_from_slice(&chunk[..n]);
        if let Some(end) = buf[searched_from..].windows(4).position(|w| w == b"\r\n\r\n") {
            buf.truncate(searched_from + end);
            return Ok(RequestHead::Complete(buf));
        }
        if buf.len() > MAX_REQUEST_BYTES {
            return Ok(RequestHead::TooLarge);
        }
    }
}

/// The response to a complete request head.
fn respond(head: &[u8], registry: &MetricsRegistry) -> Response {
    let Some(request_line) = head.split(|&b| b == b'\n').next() else {
        return Response::text(400, "Bad Request");
    };
    let Ok(request_line) = std::str::from_utf8(request_line) else {
        return Response::text(400, "Bad Request");
    };
    let mut parts = request_line.trim_end_matches('\r').split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Response::text(400, "Bad Request");
    };
    if !version.starts_with("HTTP/1.") {
        return Response::text(400, "Bad Request");
    }
    let path = target.split('?').next().unwrap_or(target);
    if path != "/metrics" {
        return Response::text(404, "Not Found");
    }
    match method {
        "GET" => {
            Response { status: 200, content_type: CONTENT_TYPE, body: registry.render(), head_only: false }
        }
        "HEAD" => {
            Response { status: 200, content_type: CONTENT_TYPE, body: registry.render(), head_only: true }
        }
        _ => Response::text(405, "Method Not Allowed"),
    }
}

/// One HTTP response, always with `Connection: close`.
struct Response {
    status: u16,
    content_type: &'static str,
    body: String,
    /// A `HEAD` answer: headers (with the body's length) but no body.
    head_only: bool,
}

impl Response {
    /// A plain-text error response whose body is its reason phrase.
    fn text(status: u16, reason: &str) -> Self {
        Response {
            status,
            content_type: "text/plain; charset=utf-8",
            body: format!("{reason}\n"),
            head_only: false,
        }
    }

    fn serialize(&self) -> Vec<u8> {
        let reason = match self.status {
            200 => "OK",
            400 => "Bad Request",
            404 => "Not Found",
            405 => "Method Not Allowed",
            431 => "Request Header Fields Too Large",
            _ => "",
        };
        let mut out = format!(
            "HTTP/1.1 {} {reason}\r\nContent-Type: {}\r\nContent-Length: {}\r\nConnection: close\r\n",
            self.status,
            self.content_type,
            self.body.len()
        );
        if self.status == 405 {
            out.push_str("Allow: GET, HEAD\r\n");
        }
        out.push_str("\r\n");
        if !self.head_only {
            out.push_str(&self.body);
        }
        out.into_bytes()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn render_follows_text_format() {
        let registry = MetricsRegistry::new();
        registry.counter_add("herd_rollouts_rejected_total", "Rollouts rejected.", &[("reason", "nan")], 1.0);
        registry.counter_add("herd_rollouts_rejected_total", "ignored help", &[("reason", "nan")], 2.0);
        registry.counter_add("herd_rollouts_rejected_total", "", &[("reason", "stale")], 1.0);
        registry.gauge_set("herd_policy_version", "Current policy version.", &[], 7.0);
        registry.gauge_set("herd_policy_version", "", &[], 8.0);
        registry.gauge_set("herd_loss", "Loss by part.", &[("part", "value"), ("actor", "a1")], -0.5);
        let expected = "\
# HELP herd_loss Loss by part.
# TYPE herd_loss gauge
herd_loss{actor=\"a1\",part=\"value\"} -0.5
# HELP herd_policy_version Current policy version.
# TYPE herd_policy_version gauge
herd_policy_version 8
# HELP herd_rollouts_rejected_total Rollouts rejected.
# TYPE herd_rollouts_rejected_total counter
herd_rollouts_rejected_total{reason=\"nan\"} 3
herd_rollouts_rejected_total{reason=\"stale\"} 1
";
        assert_eq!(registry.render(), expected);
    }

    #[test]
    fn escapes_and_special_values() {
        let registry = MetricsRegistry::new();
        registry.gauge_set("g", "a \\ b\nc", &[("path", "C:\\x \"q\"\nend")], f64::NAN);
        registry.gauge_set("h", "", &[("s", "+")], f64::INFINITY);
        registry.gauge_set("h", "", &[("s", "-")], f64::NEG_INFINITY);
        registry.gauge_set("i", "", &[], 1.5e-7);
        let expected = "\
# HELP g a \\\\ b\\nc
# TYPE g gauge
g{path=\"C:\\\\x \\\"q\\\"\\nend\"} NaN
# HELP h 
# TYPE h gauge
h{s=\"+\"} +Inf
h{s=\"-\"} -Inf
# HELP i 
# TYPE i gauge
i 0.00000015
";
        assert_eq!(registry.render(), expected);
    }

    #[test]
    fn invalid_updates_are_ignored() {
        let registry = MetricsRegistry::new();
        registry.counter_add("c_total", "c", &[], 1.0);
        registry.counter_add("c_total", "c", &[], -1.0);
        registry.counter_add("c_total", "c", &[], f64::NAN);
        registry.gauge_set("c_total", "wrong type", &[], 5.0);
        registry.gauge_set("1bad", "", &[], 1.0);
        registry.gauge_set("bad-name", "", &[], 1.0);
        registry.gauge_set("g", "", &[("__reserved", "x")], 1.0);
        registry.gauge_set("g", "", &[("a-b", "x")], 1.0);
        registry.gauge_set("g", "", &[("a", "x"), ("a", "y")], 1.0);
        assert_eq!(registry.render(), "# HELP c_total c\n# TYPE c_total counter\nc_total 1\n");
    }

    #[test]
    fn clones_share_metrics() {
        let registry = MetricsRegistry::new();
        let clone = registry.clone();
        clone.counter_add("x_total", "x", &[], 2.0);
        assert!(registry.render().contains("x_total 2\n"));
    }

    /// Sends `request` raw and returns the whole response (the server closes the connection).
    async fn fetch(addr: std::net::SocketAddr, request: &[u8]) -> String {
        let mut stream = TcpStream::connect(addr).await.unwrap();
        stream.write_all(request).await.unwrap();
        let mut response = Vec::new();
        stream.read_to_end(&mut response).await.unwrap();
        String::from_utf8(response).unwrap()
    }

    #[tokio::test]
    async fn serves_metrics_over_http() {
        let registry = MetricsRegistry::new();
        registry.counter_add("herd_rollouts_rejected_total", "Rollouts rejected.", &[("reason", "nan")], 4.0);
        // Bound before the server task starts, so connections queue instead of racing it.
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let server = tokio::spawn(serve_metrics(listener, registry.clone(), async move {
            let _ = stop_rx.await;
        }));

        let ok = fetch(addr, b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nAccept: */*\r\n\r\n").await;
        let (head, body) = ok.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 200 OK\r\n"), "{head}");
        assert!(head.contains("\r\nContent-Type: text/plain; version=0.0.4; charset=utf-8\r\n"), "{head}");
        assert!(head.contains(&format!("\r\nContent-Length: {}\r\n", body.len())), "{head}");
        assert!(head.contains("\r\nConnection: close"), "{head}");
        assert_eq!(body, registry.render());
        assert!(body.contains("herd_rollouts_rejected_total{reason=\"nan\"} 4\n"), "{body}");

        // Updates after the server started are visible on the next scrape.
        registry.gauge_set("herd_up", "Up.", &[], 1.0);
        let again = fetch(addr, b"GET /metrics?x=1 HTTP/1.0\r\n\r\n").await;
        assert!(again.starts_with("HTTP/1.1 200 OK\r\n") && again.ends_with("herd_up 1\n"), "{again}");

        let head_only = fetch(addr, b"HEAD /metrics HTTP/1.1\r\n\r\n").await;
        assert!(
            head_only.starts_with("HTTP/1.1 200 OK\r\n") && head_only.ends_with("\r\n\r\n"),
            "{head_only}"
        );

        let missing = fetch(addr, b"GET /other HTTP/1.1\r\nHost: localhost\r\n\r\n").await;
        assert!(missing.starts_with("HTTP/1.1 404 Not Found\r\n"), "{missing}");

        let post = fetch(addr, b"POST /metrics HTTP/1.1\r\n\r\n").await;
        assert!(post.starts_with("HTTP/1.1 405 Method Not Allowed\r\n"), "{post}");

        let garbage = fetch(addr, b"hello\r\n\r\n").await;
        assert!(garbage.starts_with("HTTP/1.1 400 Bad Request\r\n"), "{garbage}");

        let mut huge = b"GET /metrics HTTP/1.1\r\nX-Pad: ".to_vec();
        huge.extend(std::iter::repeat_n(b'a', 2 * MAX_REQUEST_BYTES));
        huge.extend_from_slice(b"\r\n\r\n");
        let mut stream = TcpStream::connect(addr).await.unwrap();
        // The server may close (and reset) before all of it is written; the answer comes first.
        let _ = stream.write_all(&huge).await;
        let mut response = Vec::new();
        let _ = stream.read_to_end(&mut response).await;
        assert!(response.starts_with(b"HTTP/1.1 431 "), "{}", String::from_utf8_lossy(&response));

        stop_tx.send(()).unwrap();
        server.await.unwrap().unwrap();
        assert!(TcpStream::connect(addr).await.is_err(), "listener closed after shutdown");
    }
}
