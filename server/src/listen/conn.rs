//! An accepted connection: its permit, and the header and idle limits on its reads.
use super::*;

/// What a connection's requests are doing: the requests in flight, and since when none is.
pub struct Activity {
    inflight: AtomicUsize,
    /// Moves on every request's start and end.
    epoch: AtomicU64,
    idle_since: Mutex<Instant>,
}

impl Activity {
    pub(super) fn new(now: Instant) -> Self {
        Activity {
            inflight: AtomicUsize::new(0),
            epoch: AtomicU64::new(0),
            idle_since: Mutex::new(now),
        }
    }

    /// A request started; it ends when the guard drops (its answer's body is done).
    pub fn begin(self: &Arc<Self>) -> InFlight {
        self.inflight.fetch_add(1, Ordering::SeqCst);
        self.epoch.fetch_add(1, Ordering::SeqCst);
        InFlight(self.clone())
    }
}

/// One request in flight on a connection.
pub struct InFlight(Arc<Activity>);

impl Drop for InFlight {
    fn drop(&mut self) {
        let a = &self.0;
        if a.inflight.fetch_sub(1, Ordering::SeqCst) == 1 {
            *a.idle_since.lock().unwrap_or_else(|e| e.into_inner()) = Instant::now();
        }
        a.epoch.fetch_add(1, Ordering::SeqCst);
    }
}

/// gRPC's connection info (the request extension tonic inserts for each call): the peer, and
/// the connection's [`Activity`] for [`GrpcConnLayer`].
#[derive(Clone)]
pub struct ConnInfo {
    pub local: Option<SocketAddr>,
    pub remote: Option<SocketAddr>,
    pub activity: Arc<Activity>,
}

/// An accepted TCP connection under the listener's cap, its reads within the header and idle
/// limits (see the module's note).
pub struct Conn {
    pub(super) tcp: TcpStream,
    pub(super) local: Option<SocketAddr>,
    pub(super) remote: Option<SocketAddr>,
    pub(super) _permit: OwnedSemaphorePermit,
    pub(super) stats: Stats,
    pub(super) limits: Limits,
    pub(super) proto: Proto,
    pub(super) activity: Arc<Activity>,
    pub(super) timer: Pin<Box<Sleep>>,
    pub(super) accepted: Instant,
    pub(super) read_bytes: u64,
    pub(super) seen_epoch: u64,
    /// HTTP/1: when the first byte of the next request head arrived.
    pub(super) head_started: Option<Instant>,
    pub(super) expired: bool,
}

impl Conn {
    pub fn activity(&self) -> Arc<Activity> {
        self.activity.clone()
    }

    pub fn remote_addr(&self) -> Option<SocketAddr> {
        self.remote
    }

    /// The deadline now in force and the limit it belongs to; `None` while a request is in
    /// flight.
    fn deadline(&mut self) -> Option<(Instant, bool)> {
        // (deadline, true = header limit / false = idle limit)
        if self.activity.inflight.load(Ordering::SeqCst) > 0 {
            return None;
        }
        let epoch = self.activity.epoch.load(Ordering::SeqCst);
        if epoch != self.seen_epoch {
            self.seen_epoch = epoch;
            self.head_started = None;
        }
        let l = &self.limits;
        Some(match self.proto {
            Proto::Http1 if epoch == 0 => (self.accepted + l.header_timeout, true),
            Proto::Http1 => match self.head_started {
                Some(t) => (t + l.header_timeout, true),
                None => (self.idle_since() + l.idle_timeout, false),
            },
            Proto::Http2 if self.read_bytes < H2_PREFACE_LEN => {
                (self.accepted + l.header_timeout, true)
            }
            Proto::Http2 => (self.idle_since() + l.idle_timeout, false),
        })
    }

    fn idle_since(&self) -> Instant {
        *self
            .activity
            .idle_since
            .lock()
            .unwrap_or_else(|e| e.into_inner())
    }

    /// True when a limit has passed (the reads end); arms the timer otherwise.
    fn check(&mut self, cx: &mut Context<'_>) -> bool {
        if self.expired {
            return true;
        }
        let now = Instant::now();
        let (at, header) = match self.deadline() {
            Some(d) => d,
            None => (now + RECHECK, false),
        };
        if at <= now && self.activity.inflight.load(Ordering::SeqCst) == 0 {
            self.expired = true;
            if header {
                self.stats.header.inc();
            } else {
                self.stats.idle.inc();
            }
            tracing::debug!(listener = self.stats.name, remote = ?self.remote,
                limit = if header { "header" } else { "idle" }, "closing a slow or idle connection");
            return true;
        }
        if self.timer.deadline() != at {
            self.timer.as_mut().reset(at);
        }
        // Registers the waker; when it fires, the connection's task reads again and re-checks.
        if self.timer.as_mut().poll(cx).is_ready() {
            cx.waker().wake_by_ref();
        }
        false
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        self.stats.open.dec();
    }
}

impl AsyncRead for Conn {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        if this.check(cx) {
            // EOF: hyper closes the connection.
            return Poll::Ready(Ok(()));
        }
        let before = buf.filled().len();
        let r = Pin::new(&mut this.tcp).poll_read(cx, buf);
        if let Poll::Ready(Ok(())) = r {
            let n = (buf.filled().len() - before) as u64;
            this.read_bytes += n;
            if n > 0
                && this.proto == Proto::Http1
                && this.head_started.is_none()
                && this.activity.inflight.load(Ordering::SeqCst) == 0
            {
                this.head_started = Some(Instant::now());
            }
        }
        r
    }
}

impl AsyncWrite for Conn {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write(cx, buf)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.get_mut().tcp).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }
}

impl tonic::transport::server::Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> ConnInfo {
        ConnInfo {
            local: self.local,
            remote: self.remote,
            activity: self.activity.clone(),
        }
    }
}
