//! Requests with a reply: `sitecrew scale` / `swap` → the orchestrator (channel
//! [`Channel::Requests`]) and the orchestrator → the learner ([`Channel::LearnerRequests`]).
//!
//! iceoryx2 request-response of a fixed [`Request`] and [`Reply`]. A request that reaches a
//! server before both directions of the connection are open is dropped by iceoryx2, so
//! [`RequestClient::call`] resends the same request (same id) until a reply comes or its time is
//! up, and [`RequestServer::serve`] answers a repeated id with the reply it gave before instead of
//! doing the work twice.

use std::cell::RefCell;
use std::collections::VecDeque;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory as ReqResFactory;

use crate::error::{IpcError, Result, check_schema};
use crate::run::{Channel, IpcContext};
use crate::wake::{Wake, WakeListener};

/// Bytes of text a request or reply carries (a path, an error message).
pub const MAX_TEXT: usize = 480;

/// What a request asks for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum RequestKind {
    /// Orchestrator: run `value` actor processes.
    Scale = 1,
    /// Orchestrator or learner: publish the policy of the checkpoint at `text` to the actors.
    Swap = 2,
}

impl RequestKind {
    /// The kind of a wire code.
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(Self::Scale),
            2 => Some(Self::Swap),
            _ => None,
        }
    }
}

/// A request. `#[repr(C)]`, 512 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct Request {
    /// [`crate::SCHEMA_VERSION`] of the client.
    pub schema_version: u32,
    /// [`RequestKind`] code.
    pub kind: u32,
    /// Chosen by the client; a resend carries the same id.
    pub id: u64,
    /// Scale: the actor count.
    pub value: u64,
    /// Bytes used in `text`.
    pub text_len: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// Swap: the checkpoint path, UTF-8.
    pub text: [u8; MAX_TEXT],
}

impl Default for Request {
    fn default() -> Self {
        Self { schema_version: 0, kind: 0, id: 0, value: 0, text_len: 0, reserved: 0, text: [0; MAX_TEXT] }
    }
}

/// A reply. `#[repr(C)]`, 512 bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[repr(C)]
pub struct Reply {
    /// [`crate::SCHEMA_VERSION`] of the server.
    pub schema_version: u32,
    /// 1 when done, 0 when refused (the reason is in `text`).
    pub ok: u32,
    /// The request's id.
    pub id: u64,
    /// Scale: the actor count now. Swap: the policy version the checkpoint was published as.
    pub value: u64,
    /// Bytes used in `text`.
    pub text_len: u32,
    /// Reserved, 0.
    pub reserved: u32,
    /// What was done, or why it was refused, UTF-8.
    pub text: [u8; MAX_TEXT],
}

impl Default for Reply {
    fn default() -> Self {
        Self { schema_version: 0, ok: 0, id: 0, value: 0, text_len: 0, reserved: 0, text: [0; MAX_TEXT] }
    }
}

/// Copies `s` into a text field, cut at a character boundary if it is too long.
fn put_text(s: &str, text: &mut [u8; MAX_TEXT]) -> u32 {
    let mut end = s.len().min(MAX_TEXT);
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    text[..end].copy_from_slice(&s.as_bytes()[..end]);
    end as u32
}

fn get_text(text: &[u8; MAX_TEXT], len: u32) -> String {
    String::from_utf8_lossy(&text[..(len as usize).min(MAX_TEXT)]).into_owned()
}

impl Request {
    /// A request of `kind` with `value` and `text`.
    pub fn new(kind: RequestKind, value: u64, text: &str) -> Self {
        let mut r = Request { kind: kind as u32, value, ..Default::default() };
        r.text_len = put_text(text, &mut r.text);
        r
    }

    /// Its kind; an unknown code is an error.
    pub fn kind(&self) -> Result<RequestKind> {
        RequestKind::from_code(self.kind).ok_or(IpcError::InvalidMessage {
            message: "request",
            field: "kind (1..=2)",
            expected: 1,
            got: self.kind as u64,
        })
    }

    /// Its text.
    pub fn text(&self) -> String {
        get_text(&self.text, self.text_len)
    }
}

impl Reply {
    /// A reply that says done, with `value` and a message.
    pub fn done(value: u64, message: &str) -> Self {
        let mut r = Reply { ok: 1, value, ..Default::default() };
        r.text_len = put_text(message, &mut r.text);
        r
    }

    /// A reply that says refused, and why.
    pub fn refused(reason: &str) -> Self {
        let mut r = Reply::default();
        r.text_len = put_text(reason, &mut r.text);
        r
    }

    /// Whether the request was done.
    pub fn is_ok(&self) -> bool {
        self.ok == 1
    }

    /// Its text.
    pub fn text(&self) -> String {
        get_text(&self.text, self.text_len)
    }
}

type Factory = ReqResFactory<ipc::Service, Request, (), Reply, ()>;

fn open(ctx: &IpcContext, channel: Channel) -> Result<Factory> {
    ctx.check_peer_schema(channel, MessagingPattern::RequestResponse)?;
    let name = ctx.iox_service_name(channel)?;
    ctx.node()
        .service_builder(&name)
        .request_response::<Request, Reply>()
        .max_servers(1)
        .max_clients(8)
        .max_nodes(16)
        .max_active_requests_per_client(4)
        .max_response_buffer_size(4)
        .open_or_create_with_attributes(&ctx.schema_verifier()?)
        .map_err(|e| IpcError::ipc(format!("open service {name}"), e))
}

/// The serving end (the orchestrator for [`Channel::Requests`], the learner for
/// [`Channel::LearnerRequests`]).
#[derive(Debug)]
pub struct RequestServer {
    schema_version: u32,
    server: Server<ipc::Service, Request, (), Reply, ()>,
    answered: RefCell<VecDeque<Reply>>,
    wake: WakeListener,
    _service: Factory,
}

/// The event a client notifies after sending on a request channel.
fn ready_channel(channel: Channel) -> Result<Channel> {
    match channel {
        Channel::Requests => Ok(Channel::RequestsReady),
        Channel::LearnerRequests => Ok(Channel::LearnerRequestsReady),
        other => Err(IpcError::ipc(format!("open {} as a request channel", other.name()), "it is not one")),
    }
}

impl RequestServer {
    /// Serves `channel` of the run.
    pub fn new(ctx: &IpcContext, channel: Channel) -> Result<Self> {
        let service = open(ctx, channel)?;
        let server = service
            .server_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a server on {}", ctx.service_name(channel)), e))?;
        let wake = WakeListener::new(ctx, ready_channel(channel)?)?;
        Ok(Self {
            schema_version: ctx.schema_version(),
            server,
            answered: RefCell::new(VecDeque::new()),
            wake,
            _service: service,
        })
    }

    /// Whether a request waits.
    pub fn has_requests(&self) -> Result<bool> {
        self.server.has_requests().map_err(|e| IpcError::ipc("look for requests", e))
    }

    /// The event clients notify after sending (for a [`crate::WaitSet`]).
    pub fn wake(&self) -> &WakeListener {
        &self.wake
    }

    /// Answers every waiting request with `handle` (a repeated id gets its earlier reply; a
    /// request of another schema version or an unknown kind is refused, naming why). Returns
    /// how many requests were handled anew.
    pub fn serve(&self, mut handle: impl FnMut(RequestKind, &Request) -> Reply) -> Result<usize> {
        let mut handled = 0;
        let mut answered = self.answered.borrow_mut();
        while let Some(active) = self.server.receive().map_err(|e| IpcError::ipc("receive a request", e))? {
            let req = *active.payload();
            let reply = if let Some(r) = answered.iter().find(|r| r.id == req.id) {
                *r
            } else {
                let reply = match check_schema(self.schema_version, req.schema_version) {
                    Err(e) => Reply::refused(&e.to_string()),
                    Ok(()) => match req.kind() {
                        Ok(kind) => {
                            handled += 1;
                            handle(kind, &req)
                        }
                        Err(e) => Reply::refused(&e.to_string()),
                    },
                };
                let reply = Reply { schema_version: self.schema_version, id: req.id, ..reply };
                if answered.len() == 16 {
                    answered.pop_front();
                }
                answered.push_back(reply);
                reply
            };
            // The client may be gone (it gave up): nothing to do then.
            let _ = active.send_copy(reply);
        }
        Ok(handled)
    }
}

/// The asking end (`sitecrew scale` / `swap`, the orchestrator towards the learner).
#[derive(Debug)]
pub struct RequestClient {
    schema_version: u32,
    client: Client<ipc::Service, Request, (), Reply, ()>,
    channel: Channel,
    next_id: u64,
    wake: Wake,
    _service: Factory,
}

impl RequestClient {
    /// Asks on `channel` of the run.
    pub fn new(ctx: &IpcContext, channel: Channel) -> Result<Self> {
        let service = open(ctx, channel)?;
        let client = service
            .client_builder()
            .create()
            .map_err(|e| IpcError::ipc(format!("create a client on {}", ctx.service_name(channel)), e))?;
        // Ids unique across clients: the time and the process id.
        let next_id = crate::status::unix_ns() ^ ((std::process::id() as u64) << 40);
        let wake = Wake::new(ctx, ready_channel(channel)?)?;
        Ok(Self { schema_version: ctx.schema_version(), client, channel, next_id, wake, _service: service })
    }

    /// Sends `request` and waits up to `timeout` for its reply, resending it every 100 ms until
    /// one comes; a timeout is [`IpcError::Timeout`].
    pub fn call(&mut self, request: &Request, timeout: Duration) -> Result<Reply> {
        self.next_id = self.next_id.wrapping_add(1);
        let req = Request { schema_version: self.schema_version, id: self.next_id, ..*request };
        let start = Instant::now();
        while start.elapsed() < timeout {
            let pending = self.client.send_copy(req).map_err(|e| IpcError::ipc("send a request", e))?;
            self.wake.notify()?;
            let sent = Instant::now();
            while sent.elapsed() < Duration::from_millis(100) && start.elapsed() < timeout {
                if let Some(resp) = pending.receive().map_err(|e| IpcError::ipc("receive a reply", e))? {
                    let reply = *resp.payload();
                    check_schema(self.schema_version, reply.schema_version)
                        .map_err(|error| IpcError::Schema { service: "reply".into(), error })?;
                    if reply.id == req.id {
                        return Ok(reply);
                    }
                }
                std::thread::sleep(Duration::from_millis(2));
            }
        }
        Err(IpcError::Timeout { what: format!("a reply on {} (is the run alive?)", self.channel.name()) })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn texts_round_trip_and_are_cut_at_char_boundaries() {
        let r = Request::new(RequestKind::Swap, 0, "/tmp/ckpt.safetensors");
        assert_eq!(r.text(), "/tmp/ckpt.safetensors");
        assert_eq!(r.kind().unwrap(), RequestKind::Swap);
        let long = "é".repeat(400); // 800 bytes
        let r = Reply::refused(&long);
        assert!(!r.is_ok());
        assert_eq!(r.text().len(), MAX_TEXT);
        assert!(Request { kind: 7, ..r2() }.kind().unwrap_err().to_string().contains("kind"));
        assert_eq!(size_of::<Request>(), 512);
        assert_eq!(size_of::<Reply>(), 512);
    }

    fn r2() -> Request {
        Request::new(RequestKind::Scale, 3, "")
    }
}
