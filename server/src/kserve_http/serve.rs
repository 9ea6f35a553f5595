//! Serving the HTTP port: plain TCP or TLS (each handshake on its own task), with graceful
//! shutdown, through `listen/` (connection cap, header, body and idle limits).
use std::sync::Arc;
use std::time::Duration;

use axum::Router;

/// The TLS configuration of the HTTP port: the same PEM certificate chain and key as gRPC's,
/// rustls with ring (what tonic's TLS uses), HTTP/1.1 by ALPN.
pub fn tls_acceptor(
    cert: &std::path::Path,
    key: &std::path::Path,
) -> anyhow::Result<tokio_rustls::TlsAcceptor> {
    use tokio_rustls::rustls;
    use tokio_rustls::rustls::pki_types::pem::PemObject;
    use tokio_rustls::rustls::pki_types::{CertificateDer, PrivateKeyDer};
    let certs = CertificateDer::pem_file_iter(cert)
        .and_then(|it| it.collect::<Result<Vec<_>, _>>())
        .map_err(|e| anyhow::anyhow!("{}: {e}", cert.display()))?;
    let key =
        PrivateKeyDer::from_pem_file(key).map_err(|e| anyhow::anyhow!("{}: {e}", key.display()))?;
    // ring: the provider tonic's `tls-ring` already links. rustls 0.23.48 deprecates it for
    // lacking post-quantum key exchange; aws-lc-rs would add a C toolchain build for that.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let mut config = rustls::ServerConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()?
        .with_no_client_auth()
        .with_single_cert(certs, key)?;
    config.alpn_protocols = vec![b"http/1.1".to_vec()];
    Ok(tokio_rustls::TlsAcceptor::from(Arc::new(config)))
}

/// Serves `app` on `listener` (TLS when `tls` is given, each handshake within its timeout)
/// until `shutdown` resolves; then stops accepting and lets the requests in flight finish.
/// Every connection is under the listener's cap and slow-client limits (`listen/`).
pub async fn serve(
    listener: crate::listen::Acceptor,
    app: Router,
    tls: Option<(tokio_rustls::TlsAcceptor, Duration)>,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) {
    crate::listen::serve_http1(listener, app, tls, shutdown).await
}
