//! The in-flight bytes budget: the memory held by messages that are still arriving is bounded
//! by `server.max_inflight_bytes`, not by how many streams clients open. Without it, sixteen
//! streams each holding an incomplete 16 MiB message kept 256 MiB alive.
//!
//! A tower layer wraps every request body and reads the gRPC framing (a 5-byte header: a
//! compression flag and the message's length, then the message) as the bytes pass through to
//! tonic's decoder. Each message's bytes are reserved from one budget as they arrive and held
//! until the handler comes back for the next message (by then the previous one has been
//! decoded, validated and queued or refused, so a rollout waiting for queue space still holds
//! its bytes). A body that would overrun the budget fails its stream with RESOURCE_EXHAUSTED
//! (the client retries); the connection and the other streams go on. Messages declared larger
//! than `max_message_bytes` are not reserved: tonic refuses them at their header.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll, ready};

use bytes::Bytes;
use http_body::{Frame, SizeHint};
use tonic::Status;
use tonic::body::Body;

/// The gRPC message header: a compression flag and a big-endian u32 length.
const HEADER: usize = 5;

/// One budget for the whole server.
#[derive(Debug)]
pub struct InflightBudget {
    max: u64,
    max_message: u64,
    used: AtomicU64,
}

impl InflightBudget {
    /// A budget of `max` bytes; messages over `max_message` bytes are tonic's to refuse.
    pub fn new(max: u64, max_message: u64) -> Self {
        Self { max, max_message, used: AtomicU64::new(0) }
    }

    /// Bytes reserved now.
    pub fn used(&self) -> u64 {
        self.used.load(Ordering::Acquire)
    }

    fn try_reserve(&self, n: u64) -> bool {
        self.used
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |u| (u + n <= self.max).then_some(u + n))
            .is_ok()
    }

    fn release(&self, n: u64) {
        if n > 0 {
            self.used.fetch_sub(n, Ordering::AcqRel);
        }
    }
}

/// The layer (`Server::builder().layer(…)`).
#[derive(Debug, Clone)]
pub struct InflightLayer(pub Arc<InflightBudget>);

impl<S> tower_layer::Layer<S> for InflightLayer {
    type Service = Inflight<S>;

    fn layer(&self, inner: S) -> Self::Service {
        Inflight { inner, budget: self.0.clone() }
    }
}

/// The layer's service: the request's body counted against the budget.
#[derive(Debug, Clone)]
pub struct Inflight<S> {
    inner: S,
    budget: Arc<InflightBudget>,
}

impl<S> tower_service::Service<http::Request<Body>> for Inflight<S>
where
    S: tower_service::Service<http::Request<Body>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<Body>) -> Self::Future {
        let budget = self.budget.clone();
        self.inner.call(req.map(|b| Body::new(CountedBody::new(b, budget))))
    }
}

/// A request body whose message bytes are reserved from the budget as they arrive.
#[derive(Debug)]
struct CountedBody {
    inner: Body,
    budget: Arc<InflightBudget>,
    header: [u8; HEADER],
    /// Header bytes read of the next message.
    have: usize,
    /// Payload bytes of the current message still to come.
    left: u64,
    /// Whether the current message's bytes are reserved (false for an oversized one).
    counted: bool,
    /// Reserved for the current, incomplete message.
    held: u64,
    /// Reserved for messages that completed, until the handler asks for more.
    done: u64,
    failed: bool,
}

impl CountedBody {
    fn new(inner: Body, budget: Arc<InflightBudget>) -> Self {
        Self {
            inner,
            budget,
            header: [0; HEADER],
            have: 0,
            left: 0,
            counted: false,
            held: 0,
            done: 0,
            failed: false,
        }
    }

    /// Follows the framing through `data`, reserving payload bytes.
    fn account(&mut self, mut data: &[u8]) -> Result<(), Status> {
        while !data.is_empty() {
            if self.left == 0 {
                let n = (HEADER - self.have).min(data.len());
                self.header[self.have..self.have + n].copy_from_slice(&data[..n]);
                self.have += n;
                data = &data[n..];
                if self.have == HEADER {
                    self.have = 0;
                    let [_, a, b, c, d] = self.header;
                    self.left = u32::from_be_bytes([a, b, c, d]) as u64;
                    self.counted = self.left <= self.budget.max_message;
                }
                continue;
            }
            let n = self.left.min(data.len() as u64);
            if self.counted {
                if !self.budget.try_reserve(n) {
                    return Err(Status::resource_exhausted(format!(
                        "the learner's in-flight budget (server.max_inflight_bytes = {}) is full: \
                         too many messages are arriving at once; retry",
                        self.budget.max
                    )));
                }
                self.held += n;
            }
            self.left -= n;
            data = &data[n as usize..];
            if self.left == 0 {
                self.done += std::mem::take(&mut self.held);
            }
        }
        Ok(())
    }

    fn release_all(&mut self) {
        self.budget.release(std::mem::take(&mut self.held) + std::mem::take(&mut self.done));
    }
}

impl http_body::Body for CountedBody {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let this = &mut *self;
        if this.failed {
            return Poll::Ready(None);
        }
        // The handler is back for more: what it had before has been dealt with.
        this.budget.release(std::mem::take(&mut this.done));
        let frame = ready!(Pin::new(&mut this.inner).poll_frame(cx));
        if let Some(Ok(f)) = &frame
            && let Some(data) = f.data_ref()
            && let Err(status) = this.account(data)
        {
            this.failed = true;
            this.release_all();
            return Poll::Ready(Some(Err(status)));
        }
        Poll::Ready(frame)
    }

    fn is_end_stream(&self) -> bool {
        self.failed || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

impl Drop for CountedBody {
    fn drop(&mut self) {
        self.release_all();
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn frame(len: u32) -> Vec<u8> {
        let mut v = vec![0u8];
        v.extend_from_slice(&len.to_be_bytes());
        v
    }

    #[test]
    fn bytes_are_held_until_the_handler_asks_again_and_overruns_fail() {
        let budget = Arc::new(InflightBudget::new(100, 1000));
        let mut a = CountedBody::new(Body::empty(), budget.clone());
        // A header and 30 of 60 payload bytes, split anywhere.
        a.account(&frame(60)[..3]).unwrap();
        a.account(&[&frame(60)[3..], &[7u8; 30][..]].concat()).unwrap();
        assert_eq!(budget.used(), 30);
        let mut b = CountedBody::new(Body::empty(), budget.clone());
        b.account(&[&frame(80)[..], &[7u8; 70][..]].concat()).unwrap();
        assert_eq!(budget.used(), 100);
        // One more byte overruns the budget.
        let e = a.account(&[1u8]).unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("max_inflight_bytes = 100"), "{e}");
        a.release_all();
        assert_eq!(budget.used(), 70);
        // b completes its message (and starts the next): held until released.
        b.account(&[&[7u8; 10][..], &frame(5)[..], &[1u8; 2][..]].concat()).unwrap();
        assert_eq!((b.done, b.held, budget.used()), (80, 2, 82));
        budget.release(std::mem::take(&mut b.done));
        assert_eq!(budget.used(), 2);
        drop(b);
        assert_eq!(budget.used(), 0, "a dropped body gives back what it held");
    }

    #[test]
    fn an_oversized_message_is_left_to_tonic() {
        let budget = Arc::new(InflightBudget::new(100, 1000));
        let mut a = CountedBody::new(Body::empty(), budget.clone());
        a.account(&[&frame(5000)[..], &[0u8; 500][..]].concat()).unwrap();
        assert_eq!(budget.used(), 0);
    }
}
