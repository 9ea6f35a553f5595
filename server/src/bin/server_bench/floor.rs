//! The transport's floor on this machine: the same request bytes as a POST over plain HTTP/2
//! (hyper, in this process, the server's window and frame settings), answered at once, so
//! server-bench can say how much of the request path is the platform's and how much the
//! server's gRPC stack adds.
use std::time::Instant;

use axum::body::Bytes;
use http_body_util::{BodyExt, Full};
use hyper::{Request, Response};
use hyper_util::rt::{TokioExecutor, TokioIo};

type Sender = hyper::client::conn::http2::SendRequest<Full<Bytes>>;

/// A plain HTTP/2 echo of `body`'s length: a server task that reads each request body whole
/// and answers 100 bytes, and a connection to it.
pub struct Floor {
    tx: Sender,
    body: Bytes,
}

impl Floor {
    pub async fn start(body: Bytes, max_frame: u32) -> anyhow::Result<Self> {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
        let addr = listener.local_addr()?;
        tokio::spawn(async move {
            let Ok((tcp, _)) = listener.accept().await else {
                return;
            };
            let _ = tcp.set_nodelay(true);
            let echo = hyper::service::service_fn(|req: Request<hyper::body::Incoming>| async {
                let n = req.into_body().collect().await?.to_bytes().len();
                Ok::<_, hyper::Error>(Response::new(Full::new(Bytes::from(vec![n as u8; 100]))))
            });
            let _ = hyper::server::conn::http2::Builder::new(TokioExecutor::new())
                .initial_stream_window_size(4u32 << 20)
                .initial_connection_window_size(16u32 << 20)
                .max_frame_size(max_frame)
                .serve_connection(TokioIo::new(tcp), echo)
                .await;
        });
        let tcp = tokio::net::TcpStream::connect(addr).await?;
        tcp.set_nodelay(true)?;
        let (tx, conn) = hyper::client::conn::http2::Builder::new(TokioExecutor::new())
            .initial_stream_window_size(4u32 << 20)
            .initial_connection_window_size(16u32 << 20)
            .handshake(TokioIo::new(tcp))
            .await?;
        tokio::spawn(conn);
        Ok(Floor { tx, body })
    }

    /// Milliseconds of one round trip.
    pub async fn round_trip(&mut self) -> anyhow::Result<f64> {
        let t = Instant::now();
        let req = Request::post("http://floor/")
            .header("content-type", "application/grpc")
            .body(Full::new(self.body.clone()))?;
        let answer = self.tx.send_request(req).await?;
        answer.into_body().collect().await?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    }
}
