//! The one client connector: a channel to a learner (plaintext or TLS, with the CA and the
//! server name to check), and every call carrying `authorization: Bearer <token>` when a token
//! is given. The actor, `herd status`, `herd health` and the tests all connect through here.

use std::path::PathBuf;
use std::time::Duration;

use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::interceptor::InterceptedService;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};

use crate::pb::learner_client::LearnerClient;
use crate::{Result, WireError};

/// How to reach a learner.
#[derive(Debug, Clone, Default)]
pub struct ConnectOptions {
    /// `http://host:port`, or `https://host:port` with TLS.
    pub url: String,
    /// Bearer token sent with every call.
    pub token: Option<String>,
    /// PEM CA certificate that signed the learner's certificate (TLS).
    pub tls_ca: Option<PathBuf>,
    /// The name the learner's certificate must carry, when it differs from the URL's host.
    pub tls_domain: Option<String>,
    /// Timeout for establishing the connection (default 5 s).
    pub connect_timeout: Option<Duration>,
    /// Timeout of every call (none: calls may last as long as the stream does).
    pub request_timeout: Option<Duration>,
    /// HTTP/2 keepalive pings: interval and timeout (the actor uses them to notice a lost link).
    pub keepalive: Option<(Duration, Duration)>,
}

/// Adds `authorization: Bearer <token>` to every call.
#[derive(Debug, Clone)]
pub struct TokenInterceptor(Option<MetadataValue<Ascii>>);

impl TokenInterceptor {
    /// An interceptor for `token` (none: calls go out as they are).
    pub fn new(token: Option<&str>) -> Result<Self> {
        match token {
            Some(t) => format!("Bearer {t}")
                .parse()
                .map(|v| Self(Some(v)))
                .map_err(|_| WireError::field("token", "not valid ASCII metadata")),
            None => Ok(Self(None)),
        }
    }
}

impl tonic::service::Interceptor for TokenInterceptor {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

/// A learner client whose calls carry the token.
pub type Client = LearnerClient<InterceptedService<Channel, TokenInterceptor>>;

/// The channel `opts` describe, connected.
pub async fn channel(opts: &ConnectOptions) -> Result<Channel> {
    let err = |detail: String| WireError::Connect { url: opts.url.clone(), detail };
    let mut ep = Endpoint::from_shared(opts.url.clone())
        .map_err(|e| err(format!("invalid URL ({e})")))?
        .connect_timeout(opts.connect_timeout.unwrap_or(Duration::from_secs(5)));
    if let Some(t) = opts.request_timeout {
        ep = ep.timeout(t);
    }
    if let Some((interval, timeout)) = opts.keepalive {
        ep = ep.http2_keep_alive_interval(interval).keep_alive_timeout(timeout).keep_alive_while_idle(true);
    }
    if let Some(ca) = &opts.tls_ca {
        let pem =
            std::fs::read(ca).map_err(|source| WireError::Io { path: ca.display().to_string(), source })?;
        let mut tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(pem));
        if let Some(d) = &opts.tls_domain {
            tls = tls.domain_name(d.clone());
        }
        ep = ep.tls_config(tls).map_err(|e| err(format!("TLS: {e}")))?;
    }
    ep.connect().await.map_err(|e| err(transport_cause(&e)))
}

/// A learner client over [`channel`], with the token and message limits large enough for any
/// rollout or weights message the learner accepts.
pub async fn connect(opts: &ConnectOptions) -> Result<Client> {
    let channel = channel(opts).await?;
    Ok(LearnerClient::with_interceptor(channel, TokenInterceptor::new(opts.token.as_deref())?)
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20))
}

/// The innermost cause of a transport error ("connection refused", a TLS alert, …): tonic's
/// own message is only "transport error".
fn transport_cause(e: &tonic::transport::Error) -> String {
    let mut msg = e.to_string();
    let mut src = std::error::Error::source(e);
    while let Some(s) = src {
        msg = format!("{msg}: {s}");
        src = s.source();
    }
    msg
}
