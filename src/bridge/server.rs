//! The WebSocket side of the bridge: the accept loop, one reader and one writer task per
//! client with a bounded queue, the sample batcher, the events derived from the samples,
//! and the 4 Hz status.

use super::events::EventDeriver;
use super::params;
use super::protocol::{self as fx, ClientOp, StatusLevel};
use super::upstream::{self, Requests, Upstream, UpstreamError};
use crate::log::schema::{self, Level, SAMPLE_LEN};
use crate::rt::clock::wall_ns;
use crate::sample::Sample;
use futures_util::{SinkExt, StreamExt};
use serde_json::{json, Value};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering::*};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_tungstenite::tungstenite::handshake::server::{ErrorResponse, Request, Response};
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::{self, Bytes, Message};

/// Default `--listen`.
pub const DEFAULT_LISTEN: &str = "127.0.0.1:8765";
/// Default `--client-queue`: samples queued per client, about 2 s at 2 kHz.
pub const DEFAULT_CLIENT_QUEUE: usize = 4096;
/// Default `--batch-ms`.
pub const DEFAULT_BATCH_MS: u64 = 10;
/// Default `--max-clients`.
pub const DEFAULT_MAX_CLIENTS: usize = 16;
/// How often `/msm/status` is published (and the parameters refreshed).
pub const STATUS_PERIOD: Duration = Duration::from_millis(250);
/// Default `--stuck-timeout`: a client whose socket takes no data for this long is
/// disconnected.
pub const STUCK_TIMEOUT: Duration = Duration::from_secs(30);
/// Kernel send buffer per client: with the queue, it bounds what a stuck client holds.
const CLIENT_SNDBUF: usize = 256 * 1024;
/// Largest message a client may send (parameters and service calls are small).
const MAX_CLIENT_MESSAGE: usize = 1 << 20;
/// Queue entries per client besides the samples' bound (text replies, events, status).
const CLIENT_QUEUE_ENTRIES: usize = 1024;
/// No subscription on a channel.
const NONE: u64 = u64::MAX;
/// Socket commands the `/msm/command` service forwards.
const SERVICE_COMMANDS: [&str; 9] = [
    "mode", "step", "ramp", "sine", "triangle", "chirp", "hold", "stop", "gains",
];

/// What `msmctl foxglove` was asked for.
#[derive(Debug, Clone)]
pub struct BridgeConfig {
    /// The daemon's socket.
    pub socket: PathBuf,
    pub listen: SocketAddr,
    /// Samples per second forwarded (default: the loop rate, every sample).
    pub rate_hz: Option<f64>,
    /// Forward setParameters and service calls as socket commands.
    pub allow_commands: bool,
    /// Samples queued per client before it loses them.
    pub client_queue: usize,
    /// Samples are gathered this long before one write per client.
    pub batch_ms: u64,
    pub max_clients: usize,
    /// A client whose socket takes no data for this long is disconnected.
    pub stuck_timeout: Duration,
}

/// Why the bridge could not start; msmctl prints it with its source (`a: b`).
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The first `status` request failed (the daemon is not there, or did not answer);
    /// shown as its message alone, which names the cause already.
    #[error("{0}")]
    Status(UpstreamError),
    /// The daemon answered `status` with an error (the error object).
    #[error("msmd refused `status`: {0}")]
    StatusRefused(Value),
    /// The daemon's status (shown whole) gives no usable loop rate.
    #[error("msmd's status has no loop.rate_hz: {0}")]
    NoLoopRate(Value),
    #[error("--rate {rate} Hz must be in (0, {loop_rate_hz}] Hz (the daemon's loop rate)")]
    Rate { rate: f64, loop_rate_hz: f64 },
    #[error("--max-clients must be at least 1")]
    MaxClients,
    #[error("--client-queue must be at least 1 sample")]
    ClientQueue,
    #[error("--stuck-timeout {seconds} s must be in 1..=3600 s")]
    StuckTimeout { seconds: f64 },
    #[error("--batch-ms {0} must be in 1..=1000 ms")]
    BatchMs(u64),
    #[error("cannot listen on {addr}")]
    Listen {
        addr: SocketAddr,
        source: std::io::Error,
    },
    /// The bound listener has no local address.
    #[error(transparent)]
    LocalAddr(std::io::Error),
    /// SIGTERM cannot be waited for.
    #[error(transparent)]
    Signal(std::io::Error),
}

/// Why a client's connection ended (logged, never sent).
#[derive(Debug, thiserror::Error)]
enum ConnectionError {
    #[error("WebSocket handshake")]
    Handshake(#[source] tungstenite::Error),
    #[error(transparent)]
    WebSocket(#[from] tungstenite::Error),
    /// The client's socket took nothing for `--stuck-timeout`.
    #[error("took no data for {0:?}; disconnected")]
    Stuck(Duration),
}

/// Why a forwarded socket command did not apply; sent to the client that asked.
#[derive(Debug, thiserror::Error)]
enum ForwardError {
    #[error(transparent)]
    Upstream(#[from] UpstreamError),
    /// The daemon refused `req` with this error message and code.
    #[error("msmd refused {req}: {message} ({code})")]
    Refused {
        req: Value,
        message: String,
        code: String,
    },
}

/// Samples gathered for one write: their log times and packed payloads.
struct SampleBatch {
    stamps: Vec<u64>,
    payloads: Vec<u8>,
}

impl SampleBatch {
    fn len(&self) -> usize {
        self.stamps.len()
    }
}

enum Out {
    Samples(Arc<SampleBatch>),
    /// A JSON message on `channel`.
    Json {
        channel: u32,
        timestamp_ns: u64,
        payload: Arc<Vec<u8>>,
    },
    Text(String),
    Binary(Vec<u8>),
}

struct ClientShared {
    id: u64,
    peer: SocketAddr,
    subprotocol: &'static str,
    tx: mpsc::Sender<Out>,
    stuck_timeout: Duration,
    /// Subscription id per channel (index channel − 1), [`NONE`] when unsubscribed.
    subs: [AtomicU64; 3],
    /// Parameter names subscribed to (`None`: none; empty: all).
    param_subs: Mutex<Option<Vec<String>>>,
    queued_samples: AtomicUsize,
    sent_samples: AtomicU64,
    dropped_samples: AtomicU64,
    dropped_messages: AtomicU64,
}

impl ClientShared {
    fn sub(&self, channel: u32) -> Option<u32> {
        let v = self.subs[(channel - 1) as usize].load(Acquire);
        (v != NONE).then_some(v as u32)
    }

    /// Queue a reply or a JSON message; a full queue loses it (counted).
    fn send(&self, out: Out) {
        if self.tx.try_send(out).is_err() {
            self.dropped_messages.fetch_add(1, Relaxed);
        }
    }

    fn text(&self, v: &Value) {
        self.send(Out::Text(v.to_string()));
    }

    fn report(&self) -> Value {
        let topics: Vec<&str> = [
            (fx::SAMPLE_CHANNEL, schema::SAMPLE_TOPIC),
            (fx::EVENT_CHANNEL, schema::EVENT_TOPIC),
            (fx::STATUS_CHANNEL, fx::STATUS_TOPIC),
        ]
        .into_iter()
        .filter(|(c, _)| self.sub(*c).is_some())
        .map(|(_, t)| t)
        .collect();
        json!({
            "id": self.id,
            "peer": self.peer.to_string(),
            "subprotocol": self.subprotocol,
            "subscribed": topics,
            "queued_samples": self.queued_samples.load(Relaxed),
            "sent_samples": self.sent_samples.load(Relaxed),
            "dropped_samples": self.dropped_samples.load(Relaxed),
            "dropped_messages": self.dropped_messages.load(Relaxed),
        })
    }
}

struct Hub {
    cfg: BridgeConfig,
    requests: Requests,
    clients: Mutex<Vec<Arc<ClientShared>>>,
    /// The daemon's last `status` response (`Null` until the first).
    status: Mutex<Value>,
    loop_rate_hz: f64,
    stream_rate_hz: f64,
    session: String,
    next_client: AtomicU64,
    received: AtomicU64,
    lost_upstream: AtomicU64,
    dropped_total: AtomicU64,
    reconnects: AtomicU64,
    daemon_connected: AtomicBool,
}

impl Hub {
    fn clients(&self) -> Vec<Arc<ClientShared>> {
        self.clients
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    fn status(&self) -> Value {
        self.status
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone()
    }

    fn publish_samples(&self, batch: Arc<SampleBatch>) {
        let n = batch.len();
        for c in self.clients() {
            if c.sub(fx::SAMPLE_CHANNEL).is_none() {
                continue;
            }
            let before = c.queued_samples.fetch_add(n, AcqRel);
            if before + n > self.cfg.client_queue
                || c.tx.try_send(Out::Samples(batch.clone())).is_err()
            {
                c.queued_samples.fetch_sub(n, AcqRel);
                c.dropped_samples.fetch_add(n as u64, Relaxed);
                self.dropped_total.fetch_add(n as u64, Relaxed);
            }
        }
    }

    fn publish_json(&self, channel: u32, timestamp_ns: u64, value: &Value) {
        let payload = Arc::new(value.to_string().into_bytes());
        for c in self.clients() {
            if c.sub(channel).is_some() {
                c.send(Out::Json {
                    channel,
                    timestamp_ns,
                    payload: payload.clone(),
                });
            }
        }
    }

    fn publish_event(&self, level: Level, kind: &str, seq: Option<u64>, message: &str, t: u64) {
        self.publish_event_with(level, kind, seq, message, t, vec![]);
    }

    /// An event as `foxglove.Log` JSON like the MCAP's, with `extra` fields after `event`.
    fn publish_event_with(
        &self,
        level: Level,
        kind: &str,
        seq: Option<u64>,
        message: &str,
        t: u64,
        extra: schema::Fields,
    ) {
        let mut fields = schema::note_fields(level, message, t);
        fields.retain(|(k, _)| *k != "event");
        if let Some(seq) = seq {
            fields.push(("seq", json!(seq)));
        }
        fields.push(("event", json!(kind)));
        fields.extend(extra);
        let mut out = Vec::new();
        schema::write_fields(&fields, &mut out);
        let v: Value = serde_json::from_slice(&out).expect("the event is JSON");
        self.publish_json(fx::EVENT_CHANNEL, t, &v);
    }

    fn report(&self) -> Value {
        json!({
            "clients": self.clients().iter().map(|c| c.report()).collect::<Vec<_>>(),
            "daemon_connected": self.daemon_connected.load(Relaxed),
            "socket": self.requests.path().display().to_string(),
            "listen": self.cfg.listen.to_string(),
            "commands": if self.cfg.allow_commands { "allowed" } else { "refused" },
            "loop_rate_hz": self.loop_rate_hz,
            "stream_rate_hz": self.stream_rate_hz,
            "samples_received": self.received.load(Relaxed),
            "samples_lost_upstream": self.lost_upstream.load(Relaxed),
            "samples_dropped": self.dropped_total.load(Relaxed),
            "reconnects": self.reconnects.load(Relaxed),
        })
    }

    /// Send the current parameters to every client subscribed to them.
    fn publish_parameters(&self, status: &Value) {
        for c in self.clients() {
            let names = c
                .param_subs
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone();
            if let Some(names) = names {
                let v = params::values(status, &names);
                if !v.is_empty() {
                    c.text(&fx::parameter_values(&v, None));
                }
            }
        }
    }
}

/// Run the bridge until SIGINT or SIGTERM. `ready` gets the bound address.
pub async fn run(cfg: BridgeConfig, ready: impl FnOnce(SocketAddr)) -> Result<(), BridgeError> {
    let requests = Requests::new(cfg.socket.clone());
    let status = requests
        .request(&json!({"cmd": "status"}))
        .await
        .map_err(BridgeError::Status)?;
    if status.get("ok") != Some(&Value::Bool(true)) {
        return Err(BridgeError::StatusRefused(status["error"].clone()));
    }
    let Some(loop_rate_hz) = status["loop"]["rate_hz"].as_f64().filter(|r| *r > 0.0) else {
        return Err(BridgeError::NoLoopRate(status));
    };
    let stream_rate_hz = match cfg.rate_hz {
        None => loop_rate_hz,
        Some(r) if r.is_finite() && r > 0.0 && r <= loop_rate_hz => r,
        Some(rate) => return Err(BridgeError::Rate { rate, loop_rate_hz }),
    };
    if cfg.max_clients == 0 {
        return Err(BridgeError::MaxClients);
    }
    if cfg.client_queue == 0 {
        return Err(BridgeError::ClientQueue);
    }
    if cfg.stuck_timeout < Duration::from_secs(1) || cfg.stuck_timeout > Duration::from_secs(3600) {
        return Err(BridgeError::StuckTimeout {
            seconds: cfg.stuck_timeout.as_secs_f64(),
        });
    }
    if cfg.batch_ms == 0 || cfg.batch_ms > 1000 {
        return Err(BridgeError::BatchMs(cfg.batch_ms));
    }
    let listener = TcpListener::bind(cfg.listen)
        .await
        .map_err(|source| BridgeError::Listen {
            addr: cfg.listen,
            source,
        })?;
    let bound = listener.local_addr().map_err(BridgeError::LocalAddr)?;
    let hub = Arc::new(Hub {
        cfg: BridgeConfig {
            listen: bound,
            ..cfg
        },
        requests,
        clients: Mutex::new(Vec::new()),
        status: Mutex::new(status),
        loop_rate_hz,
        stream_rate_hz,
        session: wall_ns().to_string(),
        next_client: AtomicU64::new(1),
        received: AtomicU64::new(0),
        lost_upstream: AtomicU64::new(0),
        dropped_total: AtomicU64::new(0),
        reconnects: AtomicU64::new(0),
        daemon_connected: AtomicBool::new(false),
    });
    ready(bound);

    let (up_tx, up_rx) = mpsc::channel::<Upstream>(16 * 1024);
    let tasks = [
        tokio::spawn(upstream_loop(hub.clone(), up_tx)),
        tokio::spawn(batcher(hub.clone(), up_rx)),
        tokio::spawn(status_loop(hub.clone())),
        tokio::spawn(accept_loop(hub.clone(), listener)),
    ];
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        .map_err(BridgeError::Signal)?;
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {}
        _ = term.recv() => {}
    }
    for t in tasks {
        t.abort();
    }
    Ok(())
}

async fn upstream_loop(hub: Arc<Hub>, tx: mpsc::Sender<Upstream>) {
    let path = hub.cfg.socket.clone();
    loop {
        let why = match upstream::stream(&path, hub.stream_rate_hz, &tx).await {
            Ok(()) => "msmd closed the sample stream".to_string(),
            Err(e) => e.to_string(),
        };
        if tx.send(Upstream::Lost(why)).await.is_err() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

async fn batcher(hub: Arc<Hub>, mut rx: mpsc::Receiver<Upstream>) {
    let period = Duration::from_millis(hub.cfg.batch_ms);
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let every = ((hub.loop_rate_hz / hub.stream_rate_hz).round() as u64).max(1);
    let mut events = EventDeriver::new(every, hub.loop_rate_hz);
    let mut inbox = Vec::with_capacity(1024);
    let mut batch = SampleBatch {
        stamps: Vec::new(),
        payloads: Vec::new(),
    };
    // Flush early past this many samples so a write stays small.
    let max_batch = ((hub.stream_rate_hz * period.as_secs_f64()).ceil() as usize).clamp(1, 512);
    let flush = |batch: &mut SampleBatch| {
        if !batch.stamps.is_empty() {
            let full = std::mem::replace(
                batch,
                SampleBatch {
                    stamps: Vec::with_capacity(max_batch),
                    payloads: Vec::with_capacity(max_batch * SAMPLE_LEN),
                },
            );
            hub.publish_samples(Arc::new(full));
        }
    };
    loop {
        tokio::select! {
            n = rx.recv_many(&mut inbox, 1024) => {
                if n == 0 {
                    return;
                }
                for up in inbox.drain(..) {
                    match up {
                        Upstream::Sample(s) => {
                            hub.received.fetch_add(1, Relaxed);
                            for ev in events.observe(&s) {
                                if ev.kind == "samples_lost" {
                                    hub.lost_upstream.fetch_add(ev.count, Relaxed);
                                }
                                publish_derived(&hub, &ev, s.log_time_ns);
                            }
                            push(&mut batch, &s);
                            if batch.len() >= max_batch {
                                flush(&mut batch);
                            }
                        }
                        Upstream::Connected { rate_hz } => {
                            if hub.daemon_connected.swap(true, AcqRel) {
                                continue;
                            }
                            events.reset();
                            hub.publish_event(Level::Info, "bridge_connected", None,
                                &format!("bridge subscribed to msmd at {rate_hz} Hz"), wall_ns());
                        }
                        Upstream::Lost(why) => {
                            flush(&mut batch);
                            if hub.daemon_connected.swap(false, AcqRel) {
                                hub.reconnects.fetch_add(1, Relaxed);
                                hub.publish_event(Level::Error, "bridge_disconnected", None,
                                    &format!("bridge lost msmd: {why}; retrying"), wall_ns());
                            }
                        }
                    }
                }
            }
            _ = tick.tick() => {
                flush(&mut batch);
                if let Some(ev) = events.flush_overruns() {
                    publish_derived(&hub, &ev, wall_ns());
                }
            }
        }
    }
}

fn publish_derived(hub: &Hub, ev: &super::events::Event, t: u64) {
    let mut extra: schema::Fields = Vec::new();
    if ev.count > 0 {
        extra.push(("count", json!(ev.count)));
    }
    if let Some((a, b)) = ev.cycles {
        extra.push(("cycles", json!([a, b])));
    }
    hub.publish_event_with(ev.level, ev.kind, Some(ev.seq), &ev.message, t, extra);
}

fn push(batch: &mut SampleBatch, s: &Sample) {
    batch.stamps.push(s.log_time_ns);
    schema::encode(s, &mut batch.payloads);
}

async fn status_loop(hub: Arc<Hub>) {
    let mut tick = tokio::time::interval(STATUS_PERIOD);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut last_params = Vec::new();
    loop {
        tick.tick().await;
        let daemon_error: Option<String>;
        let daemon = match hub.requests.request(&json!({"cmd": "status"})).await {
            Ok(v) if v.get("ok") == Some(&Value::Bool(true)) => {
                daemon_error = None;
                *hub.status.lock().unwrap_or_else(|e| e.into_inner()) = v.clone();
                let p = params::values(&v, &[]);
                if p != last_params {
                    if !last_params.is_empty() {
                        hub.publish_parameters(&v);
                    }
                    last_params = p;
                }
                v
            }
            Ok(v) => {
                daemon_error = Some(format!("msmd refused status: {}", v["error"]));
                Value::Null
            }
            Err(e) => {
                daemon_error = Some(e.to_string());
                Value::Null
            }
        };
        let mut bridge = hub.report();
        bridge["daemon_error"] = json!(daemon_error);
        hub.publish_json(
            fx::STATUS_CHANNEL,
            wall_ns(),
            &json!({"daemon": daemon, "bridge": bridge}),
        );
    }
}

async fn accept_loop(hub: Arc<Hub>, listener: TcpListener) {
    loop {
        let (stream, peer) = match listener.accept().await {
            Ok(x) => x,
            Err(e) => {
                tracing::warn!("accept: {e}");
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        let hub = hub.clone();
        tokio::spawn(async move {
            if let Err(e) = client(hub, stream, peer).await {
                tracing::info!(%peer, "client: {e}");
            }
        });
    }
}

fn http_error(status: u16, body: String) -> ErrorResponse {
    let mut r = ErrorResponse::new(Some(body));
    *r.status_mut() = tokio_tungstenite::tungstenite::http::StatusCode::from_u16(status)
        .expect("a valid status code");
    r
}

async fn client(hub: Arc<Hub>, stream: TcpStream, peer: SocketAddr) -> Result<(), ConnectionError> {
    let _ = stream.set_nodelay(true);
    let _ =
        nix::sys::socket::setsockopt(&stream, nix::sys::socket::sockopt::SndBuf, &CLIENT_SNDBUF);
    let full = hub.clients().len() >= hub.cfg.max_clients;
    let max = hub.cfg.max_clients;
    let mut chosen: Option<&'static str> = None;
    let config = WebSocketConfig::default()
        .max_message_size(Some(MAX_CLIENT_MESSAGE))
        .max_frame_size(Some(MAX_CLIENT_MESSAGE))
        .max_write_buffer_size(4 << 20);
    let ws = tokio_tungstenite::accept_hdr_async_with_config(
        stream,
        |req: &Request, mut res: Response| {
            let offered = req
                .headers()
                .get_all("sec-websocket-protocol")
                .iter()
                .filter_map(|h| h.to_str().ok());
            let Some(sub) = fx::select_subprotocol(offered) else {
                return Err(http_error(
                    400,
                    format!(
                        "offer one of the WebSocket subprotocols {} in Sec-WebSocket-Protocol\n",
                        fx::SUBPROTOCOLS.join(", ")
                    ),
                ));
            };
            if full {
                return Err(http_error(
                    503,
                    format!("too many clients (at most {max}); try again later\n"),
                ));
            }
            res.headers_mut()
                .insert("sec-websocket-protocol", HeaderValue::from_static(sub));
            chosen = Some(sub);
            Ok(res)
        },
        Some(config),
    )
    .await
    .map_err(ConnectionError::Handshake)?;
    let subprotocol = chosen.expect("the handshake chose a subprotocol");
    let (sink, mut source) = ws.split();
    let (tx, rx) = mpsc::channel::<Out>(CLIENT_QUEUE_ENTRIES);
    let shared = Arc::new(ClientShared {
        id: hub.next_client.fetch_add(1, Relaxed),
        peer,
        subprotocol,
        tx,
        stuck_timeout: hub.cfg.stuck_timeout,
        subs: [
            AtomicU64::new(NONE),
            AtomicU64::new(NONE),
            AtomicU64::new(NONE),
        ],
        param_subs: Mutex::new(None),
        queued_samples: AtomicUsize::new(0),
        sent_samples: AtomicU64::new(0),
        dropped_samples: AtomicU64::new(0),
        dropped_messages: AtomicU64::new(0),
    });
    tracing::info!(%peer, id = shared.id, subprotocol, "client connected");
    shared.text(&fx::server_info(
        &hub.session,
        hub.cfg.allow_commands,
        hub.loop_rate_hz,
    ));
    shared.text(&fx::advertise());
    shared.text(&fx::advertise_services());
    hub.clients
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .push(shared.clone());
    let mut writer = tokio::spawn(writer(sink, rx, shared.clone()));
    let reader = async {
        while let Some(msg) = source.next().await {
            match msg? {
                Message::Text(t) => handle_text(&hub, &shared, t.as_str()).await,
                Message::Binary(b) => handle_binary(&hub, &shared, &b).await,
                Message::Close(_) => break,
                _ => {}
            }
        }
        Ok::<(), ConnectionError>(())
    };
    // A writer that gave up on a stuck client ends the connection too.
    let result = tokio::select! {
        r = reader => r,
        _ = &mut writer => Ok(()),
    };
    hub.clients
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .retain(|c| c.id != shared.id);
    writer.abort();
    tracing::info!(%peer, id = shared.id, dropped = shared.dropped_samples.load(Relaxed), "client left");
    result
}

type Sink = futures_util::stream::SplitSink<tokio_tungstenite::WebSocketStream<TcpStream>, Message>;

/// Everything queued is fed, then flushed once: one write per batch.
async fn writer(mut sink: Sink, mut rx: mpsc::Receiver<Out>, c: Arc<ClientShared>) {
    let result = async {
        while let Some(first) = rx.recv().await {
            let mut next = Some(first);
            let mut fed = 0;
            while let Some(out) = next.take() {
                feed(&mut sink, out, &c).await?;
                fed += 1;
                if fed < 64 {
                    next = rx.try_recv().ok();
                }
            }
            match tokio::time::timeout(c.stuck_timeout, sink.flush()).await {
                Ok(r) => r?,
                Err(_) => return Err(ConnectionError::Stuck(c.stuck_timeout)),
            }
        }
        Ok::<(), ConnectionError>(())
    }
    .await;
    if let Err(e) = result {
        tracing::info!(peer = %c.peer, id = c.id, "client writer: {e}");
    }
    // A stuck client would not take the close frame either.
    let _ = tokio::time::timeout(Duration::from_secs(1), sink.close()).await;
}

async fn feed_one(sink: &mut Sink, m: Message, c: &ClientShared) -> Result<(), ConnectionError> {
    match tokio::time::timeout(c.stuck_timeout, sink.feed(m)).await {
        Ok(r) => Ok(r?),
        Err(_) => Err(ConnectionError::Stuck(c.stuck_timeout)),
    }
}

async fn feed(sink: &mut Sink, out: Out, c: &ClientShared) -> Result<(), ConnectionError> {
    match out {
        Out::Samples(batch) => {
            c.queued_samples.fetch_sub(batch.len(), AcqRel);
            let Some(sub) = c.sub(fx::SAMPLE_CHANNEL) else {
                return Ok(());
            };
            for (i, &t) in batch.stamps.iter().enumerate() {
                let mut frame = Vec::with_capacity(fx::MESSAGE_DATA_HEADER + SAMPLE_LEN);
                let payload = &batch.payloads[i * SAMPLE_LEN..(i + 1) * SAMPLE_LEN];
                fx::message_data(sub, t, payload, &mut frame);
                feed_one(sink, Message::Binary(Bytes::from(frame)), c).await?;
            }
            c.sent_samples.fetch_add(batch.len() as u64, Relaxed);
        }
        Out::Json {
            channel,
            timestamp_ns,
            payload,
        } => {
            if let Some(sub) = c.sub(channel) {
                let mut frame = Vec::with_capacity(fx::MESSAGE_DATA_HEADER + payload.len());
                fx::message_data(sub, timestamp_ns, &payload, &mut frame);
                feed_one(sink, Message::Binary(Bytes::from(frame)), c).await?;
            }
        }
        Out::Text(t) => feed_one(sink, Message::Text(t.into()), c).await?,
        Out::Binary(b) => feed_one(sink, Message::Binary(Bytes::from(b)), c).await?,
    }
    Ok(())
}

fn error_status(c: &ClientShared, message: &str) {
    c.text(&fx::status(StatusLevel::Error, message));
}

async fn handle_text(hub: &Hub, c: &ClientShared, text: &str) {
    let op = match fx::parse_client_text(text) {
        Ok(op) => op,
        Err(e) => return error_status(c, &format!("message refused: {e}")),
    };
    match op {
        ClientOp::Subscribe(subs) => {
            for (id, channel) in subs {
                if !(1..=3).contains(&channel) {
                    error_status(
                        c,
                        &format!("subscribe: no channel {channel} (advertised: 1, 2, 3)"),
                    );
                    continue;
                }
                let in_use = (1..=3u32).any(|ch| c.sub(ch) == Some(id));
                if in_use {
                    error_status(c, &format!("subscribe: subscription id {id} is in use"));
                    continue;
                }
                c.subs[(channel - 1) as usize].store(id as u64, Release);
            }
        }
        ClientOp::Unsubscribe(ids) => {
            for id in ids {
                for slot in &c.subs {
                    let _ = slot.compare_exchange(id as u64, NONE, AcqRel, Relaxed);
                }
            }
        }
        ClientOp::GetParameters { names, id } => {
            let v = params::values(&hub.status(), &names);
            c.text(&fx::parameter_values(&v, id.as_deref()));
        }
        ClientOp::SetParameters { params: p, id } => set_parameters(hub, c, &p, id).await,
        ClientOp::SubscribeParameterUpdates(names) => {
            let mut subs = c.param_subs.lock().unwrap_or_else(|e| e.into_inner());
            match (&mut *subs, names.is_empty()) {
                (_, true) => *subs = Some(Vec::new()),
                (Some(list), false) if !list.is_empty() => {
                    for n in names {
                        if !list.contains(&n) {
                            list.push(n);
                        }
                    }
                }
                (Some(_), false) => {}
                (None, false) => *subs = Some(names),
            }
        }
        ClientOp::UnsubscribeParameterUpdates(names) => {
            let mut subs = c.param_subs.lock().unwrap_or_else(|e| e.into_inner());
            if names.is_empty() {
                *subs = None;
            } else if let Some(list) = subs.as_mut() {
                list.retain(|n| !names.contains(n));
                if list.is_empty() {
                    *subs = None;
                }
            }
        }
        ClientOp::Unsupported(op) => error_status(
            c,
            &format!(
                "`{op}` refused: the bridge offers parameters and the {} service, not \
                 clientPublish, connection graphs or assets",
                fx::COMMAND_SERVICE_NAME
            ),
        ),
    }
}

/// Forward one socket command with the bridge's own socket rights.
async fn forward(hub: &Hub, c: &ClientShared, req: &Value) -> Result<Value, ForwardError> {
    let resp = hub.requests.request(req).await?;
    let ok = resp.get("ok") == Some(&Value::Bool(true));
    let message = if ok {
        format!("client {} ({}) sent {req}: applied", c.id, c.peer)
    } else {
        format!(
            "client {} ({}) sent {req}: msmd refused: {} ({})",
            c.id,
            c.peer,
            resp["error"]["message"].as_str().unwrap_or("?"),
            resp["error"]["code"].as_str().unwrap_or("?"),
        )
    };
    let level = if ok { Level::Info } else { Level::Warning };
    hub.publish_event(level, "bridge_command", None, &message, wall_ns());
    if ok {
        Ok(resp)
    } else {
        Err(ForwardError::Refused {
            req: req.clone(),
            message: resp["error"]["message"].as_str().unwrap_or("?").to_string(),
            code: resp["error"]["code"].as_str().unwrap_or("?").to_string(),
        })
    }
}

async fn refresh_status(hub: &Hub) -> Value {
    if let Ok(v) = hub.requests.request(&json!({"cmd": "status"})).await {
        if v.get("ok") == Some(&Value::Bool(true)) {
            *hub.status.lock().unwrap_or_else(|e| e.into_inner()) = v;
        }
    }
    hub.status()
}

async fn set_parameters(hub: &Hub, c: &ClientShared, p: &[(String, Value)], id: Option<String>) {
    let names: Vec<String> = p.iter().map(|(n, _)| n.clone()).collect();
    let reply = |status: &Value| {
        if id.is_some() {
            c.text(&fx::parameter_values(
                &params::values(status, &names),
                id.as_deref(),
            ));
        }
    };
    if !hub.cfg.allow_commands {
        error_status(
            c,
            &format!(
                "setParameters refused ({}): msmctl foxglove runs without --allow-commands; \
                 parameters are read-only",
                names.join(", ")
            ),
        );
        return reply(&hub.status());
    }
    let status = hub.status();
    let req = match params::command_for(p, &status) {
        Ok(r) => r,
        Err(e) => {
            error_status(c, &format!("setParameters refused, nothing changed: {e}"));
            return reply(&status);
        }
    };
    match forward(hub, c, &req).await {
        Ok(_) => {
            let status = refresh_status(hub).await;
            c.text(&fx::status(StatusLevel::Info, &format!("applied {req}")));
            reply(&status);
            hub.publish_parameters(&status);
        }
        Err(e) => {
            error_status(c, &format!("setParameters: {e}"));
            reply(&status);
        }
    }
}

async fn handle_binary(hub: &Hub, c: &ClientShared, b: &[u8]) {
    let call = match fx::parse_client_binary(b) {
        Ok(call) => call,
        Err(e) => return error_status(c, &format!("binary message refused: {e}")),
    };
    let fail = |message: String| {
        c.text(&fx::service_call_failure(
            call.service_id,
            call.call_id,
            &message,
        ));
    };
    if call.service_id != fx::COMMAND_SERVICE {
        return fail(format!(
            "no service {} (advertised: {} = {})",
            call.service_id,
            fx::COMMAND_SERVICE,
            fx::COMMAND_SERVICE_NAME
        ));
    }
    if call.encoding != "json" {
        return fail(format!(
            "{}: encoding {:?} refused (json only)",
            fx::COMMAND_SERVICE_NAME,
            call.encoding
        ));
    }
    if !hub.cfg.allow_commands {
        return fail(format!(
            "{} refused: msmctl foxglove runs without --allow-commands",
            fx::COMMAND_SERVICE_NAME
        ));
    }
    let req: Value = match serde_json::from_slice(&call.payload) {
        Ok(v) => v,
        Err(e) => {
            return fail(format!(
                "{}: the request is not valid JSON: {e}",
                fx::COMMAND_SERVICE_NAME
            ))
        }
    };
    let cmd = req.get("cmd").and_then(Value::as_str);
    match cmd {
        Some(cmd) if SERVICE_COMMANDS.contains(&cmd) && req.get("id").is_none() => {}
        _ => {
            return fail(format!(
                "{}: a request is one socket command object with `cmd` one of {} (and no `id`), \
                 got {req}",
                fx::COMMAND_SERVICE_NAME,
                SERVICE_COMMANDS.join(", ")
            ))
        }
    }
    match forward(hub, c, &req).await {
        Ok(resp) => {
            let mut resp = resp;
            if let Some(o) = resp.as_object_mut() {
                o.remove("id");
            }
            c.send(Out::Binary(fx::service_call_response(
                call.service_id,
                call.call_id,
                "json",
                resp.to_string().as_bytes(),
            )));
            let status = refresh_status(hub).await;
            hub.publish_parameters(&status);
        }
        Err(e) => fail(e.to_string()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// msmctl prints a start failure with its sources (`{:#}`): the same chain as the
    /// anyhow contexts gave, each cause once.
    #[test]
    fn start_failures_print_as_before() {
        let chain = |e: BridgeError| format!("{:#}", anyhow::Error::from(e));
        let listen: SocketAddr = "127.0.0.1:8765".parse().unwrap();
        assert_eq!(
            chain(BridgeError::Listen {
                addr: listen,
                source: std::io::Error::other("address in use"),
            }),
            "cannot listen on 127.0.0.1:8765: address in use"
        );
        assert_eq!(
            chain(BridgeError::Status(UpstreamError::Connect {
                path: "/run/msmd/msmd.sock".into(),
                source: std::io::Error::other("no such file"),
            })),
            "cannot connect to msmd at /run/msmd/msmd.sock: no such file"
        );
        assert_eq!(
            chain(BridgeError::StatusRefused(json!({"code": "busy"}))),
            r#"msmd refused `status`: {"code":"busy"}"#
        );
        assert_eq!(
            chain(BridgeError::Rate {
                rate: 5000.0,
                loop_rate_hz: 2000.0
            }),
            "--rate 5000 Hz must be in (0, 2000] Hz (the daemon's loop rate)"
        );
        assert_eq!(
            chain(BridgeError::StuckTimeout { seconds: 0.5 }),
            "--stuck-timeout 0.5 s must be in 1..=3600 s"
        );
        assert_eq!(
            ForwardError::Refused {
                req: json!({"cmd": "stop"}),
                message: "not now".into(),
                code: "busy".into(),
            }
            .to_string(),
            r#"msmd refused {"cmd":"stop"}: not now (busy)"#
        );
    }
}
