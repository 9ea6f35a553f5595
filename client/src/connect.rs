//! Connecting to the server: plain or TLS, with errors that say what to check, and the bearer
//! token on each request.
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{anyhow, bail, Context, Result};
use evadrive_proto::planner as pb;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

pub type Planner = pb::planner_client::PlannerClient<Channel>;

/// `host:port` or a URL; plain host:port means `http://`.
pub fn endpoint_url(addr: &str) -> String {
    if addr.contains("://") {
        addr.to_string()
    } else {
        format!("http://{addr}")
    }
}

/// TLS settings of a connection. TLS is on for an `https://` address, or a plain `host:port`
/// when any of these is set.
#[derive(Clone, Debug, Default)]
pub struct Tls {
    /// PEM CA certificates to trust, instead of the system's trust store.
    pub ca: Option<PathBuf>,
    /// The name the server's certificate must carry (also sent as SNI), instead of the
    /// address's host.
    pub domain: Option<String>,
    /// A client certificate and its key (PEM), for a server that requires one
    /// (`--tls-client-ca`): both or neither.
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
}

impl Tls {
    fn wanted(&self) -> bool {
        self.ca.is_some() || self.domain.is_some() || self.cert.is_some() || self.key.is_some()
    }

    /// The URL to dial: `https://` for a plain address when TLS is wanted.
    pub fn url(&self, addr: &str) -> Result<String> {
        if !addr.contains("://") && self.wanted() {
            return Ok(format!("https://{addr}"));
        }
        let url = endpoint_url(addr);
        if self.wanted() && !url.starts_with("https://") {
            bail!("--tls-* options given with {url}: use https:// or a plain host:port");
        }
        Ok(url)
    }

    fn config(&self) -> Result<ClientTlsConfig> {
        let read = |p: &Path, what: &str| {
            std::fs::read(p).with_context(|| format!("{what} {}", p.display()))
        };
        let mut c = ClientTlsConfig::new();
        c = match &self.ca {
            Some(p) => {
                let pem = read(p, "--tls-ca")?;
                if !pem.windows(27).any(|w| w == b"-----BEGIN CERTIFICATE-----") {
                    bail!("--tls-ca {} holds no PEM certificate", p.display());
                }
                c.ca_certificate(Certificate::from_pem(pem))
            }
            None => c.with_native_roots(),
        };
        if let Some(d) = &self.domain {
            c = c.domain_name(d.clone());
        }
        match (&self.cert, &self.key) {
            (Some(cert), Some(key)) => {
                c = c.identity(Identity::from_pem(
                    read(cert, "--tls-cert")?,
                    read(key, "--tls-key")?,
                ))
            }
            (None, None) => {}
            _ => bail!("--tls-cert and --tls-key go together"),
        }
        Ok(c)
    }
}

/// Connects in plain text, with a connect timeout and an error that says what to check.
pub async fn connect(addr: &str) -> Result<Channel> {
    connect_with(addr, &Tls::default()).await
}

/// Connects, over TLS for `https://` or when `tls` sets anything (see [`Tls`]).
pub async fn connect_with(addr: &str, tls: &Tls) -> Result<Channel> {
    let url = tls.url(addr)?;
    let https = url.starts_with("https://");
    let mut ep = Endpoint::from_shared(url.clone())
        .with_context(|| format!("{addr:?} is not a valid address"))?
        .connect_timeout(Duration::from_secs(5))
        .tcp_nodelay(true)
        .initial_stream_window_size(4u32 << 20)
        .initial_connection_window_size(16u32 << 20);
    if https {
        ep = ep
            .tls_config(tls.config()?)
            .map_err(|e| anyhow!("TLS settings: {}", error_chain(&e)))?;
    }
    ep.connect().await.map_err(|e| {
        let hint = if https {
            "is the server's certificate signed by a CA of --tls-ca (or of the system), and does \
             it name the address's host or --tls-domain? Does the server serve TLS (--tls-cert)?"
        } else {
            "is evadrive-server running? start it with `cargo run --release -p evadrive-server`, \
             or pass --addr; a server with --tls-cert needs https:// or --tls-ca"
        };
        anyhow!(
            "cannot reach the server at {url}: {}\n  ({hint})",
            error_chain(&e)
        )
    })
}

pub fn planner(ch: Channel) -> Planner {
    pb::planner_client::PlannerClient::new(ch)
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20)
}

fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(x) = src {
        // Some errors print their source too: say each cause once.
        let t = x.to_string();
        if !s.contains(&t) {
            s.push_str(": ");
            s.push_str(&t);
        }
        src = x.source();
    }
    s
}

/// A refusal from the server, readable: the status code's name and the server's message.
pub fn describe_status(s: &tonic::Status) -> String {
    let hint = match s.code() {
        tonic::Code::Unavailable => " (server unreachable or shutting down)",
        tonic::Code::ResourceExhausted => " (queue full: back off and retry)",
        tonic::Code::Unauthenticated => " (pass --token, or set EVADRIVE_AUTH_TOKEN)",
        tonic::Code::InvalidArgument => " (the scene does not fit this model?)",
        _ => "",
    };
    // A transport failure keeps its cause in the source chain.
    let mut message = s.message().to_string();
    if let Some(src) = std::error::Error::source(s) {
        let cause = error_chain(src);
        if cause.contains(&message) {
            message = cause;
        } else if !message.contains(&cause) {
            message = format!("{message}: {cause}");
        }
    }
    // The connection broke under the call: with TLS 1.3 a server that refuses the client's
    // certificate (or a TLS server spoken to in plain text) shows only this.
    let hint = if message.contains("transport error") || message.contains("h2 protocol error") {
        " (the connection failed: a server with --tls-cert needs https:// or --tls-ca, one with \
         --tls-client-ca a client certificate its CA signed: --tls-cert and --tls-key)"
    } else {
        hint
    };
    format!("server refused: {:?}: {message}{hint}", s.code())
}

/// Wraps a message, with the bearer token when one is given.
pub fn request<T>(msg: T, token: Option<&str>) -> Result<tonic::Request<T>> {
    let mut r = tonic::Request::new(msg);
    if let Some(t) = token {
        r.metadata_mut().insert(
            "authorization",
            format!("Bearer {t}")
                .parse()
                .map_err(|_| anyhow!("the token is not a valid header value"))?,
        );
    }
    Ok(r)
}
