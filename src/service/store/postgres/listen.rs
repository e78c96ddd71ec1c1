//! The queue's wake-ups: one connection per store that `LISTEN`s on [`CHANNEL`] and hands
//! each notification, as a [`QueueEvent`], to every subscriber.
//!
//! The connection is its own (not the pool's: a pooled connection is shared, and its
//! `LISTEN` would go with it). It is opened at the first subscription; when it drops, it is
//! reopened after a second, and the subscribers get [`QueueEvent::Resync`], since anything
//! may have happened meanwhile.

use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use futures_util::StreamExt;
use tokio::sync::mpsc;
use tokio_postgres::AsyncMessage;
use tokio_postgres_rustls::MakeRustlsConnect;
use uuid::Uuid;

use super::CHANNEL;
use crate::service::lock;
use crate::service::store::{EventSink, QueueEvent, StoreError, StoreResult};

/// How long the first subscription waits for the `LISTEN` to be in place.
const FIRST_LISTEN: Duration = Duration::from_secs(10);
/// The pause before a dropped listening connection is reopened.
const RECONNECT_AFTER: Duration = Duration::from_secs(1);

pub(super) struct Listener {
    config: tokio_postgres::Config,
    tls: MakeRustlsConnect,
    rt: tokio::runtime::Handle,
    sinks: Arc<Mutex<Vec<EventSink>>>,
    started: OnceLock<()>,
}

impl Listener {
    pub(super) fn new(
        config: tokio_postgres::Config,
        tls: MakeRustlsConnect,
        rt: tokio::runtime::Handle,
    ) -> Listener {
        Listener {
            config,
            tls,
            rt,
            sinks: Arc::default(),
            started: OnceLock::new(),
        }
    }

    /// Adds a subscriber; the first one starts the listening task and waits (at most
    /// [`FIRST_LISTEN`]) until it listens, so that nothing committed after this returns is
    /// missed.
    pub(super) fn subscribe(&self, sink: EventSink) -> StoreResult<()> {
        lock(&self.sinks).push(sink);
        let mut first = None;
        self.started.get_or_init(|| {
            let (tx, rx) = std::sync::mpsc::sync_channel(1);
            first = Some(rx);
            let (config, tls, sinks) = (self.config.clone(), self.tls.clone(), self.sinks.clone());
            self.rt.spawn(listen(config, tls, sinks, tx));
        });
        if let Some(rx) = first {
            match rx.recv_timeout(FIRST_LISTEN) {
                Ok(Ok(())) => {}
                Ok(Err(e)) => return Err(e),
                Err(_) => {
                    tracing::warn!("the store's listener is not up yet; polling covers meanwhile")
                }
            }
        }
        Ok(())
    }
}

/// What a payload on [`CHANNEL`] means (None: not ours).
pub(super) fn parse(payload: &str) -> Option<QueueEvent> {
    match payload {
        "queued" => return Some(QueueEvent::Queued),
        "delivery" => return Some(QueueEvent::Delivery),
        _ => {}
    }
    let (kind, id) = payload.split_once(':')?;
    let id = Uuid::parse_str(id).ok()?;
    match kind {
        "cancel" => Some(QueueEvent::CancelRequested(id)),
        "changed" => Some(QueueEvent::Changed(id)),
        _ => None,
    }
}

fn deliver(sinks: &Mutex<Vec<EventSink>>, ev: QueueEvent) {
    for s in lock(sinks).iter() {
        s(ev);
    }
}

/// Listens for as long as the runtime runs, reconnecting when the connection drops; says
/// on `first` whether the first `LISTEN` took.
async fn listen(
    config: tokio_postgres::Config,
    tls: MakeRustlsConnect,
    sinks: Arc<Mutex<Vec<EventSink>>>,
    first: std::sync::mpsc::SyncSender<StoreResult<()>>,
) {
    let mut first = Some(first);
    loop {
        match config.connect(tls.clone()).await {
            Ok((client, mut connection)) => {
                let (tx, mut rx) = mpsc::unbounded_channel();
                // The connection delivers notifications only while polled for messages.
                let driver = tokio::spawn(async move {
                    let mut messages =
                        futures_util::stream::poll_fn(move |cx| connection.poll_message(cx));
                    while let Some(m) = messages.next().await {
                        match m {
                            Ok(AsyncMessage::Notification(n)) => {
                                if tx.send(n.payload().to_string()).is_err() {
                                    break;
                                }
                            }
                            Ok(_) => {}
                            Err(e) => {
                                tracing::warn!(error = %e, "the store's listener lost its connection");
                                break;
                            }
                        }
                    }
                });
                match client.batch_execute(&format!("LISTEN {CHANNEL}")).await {
                    Ok(()) => {
                        match first.take() {
                            Some(f) => {
                                let _ = f.send(Ok(()));
                            }
                            None => deliver(&sinks, QueueEvent::Resync),
                        }
                        while let Some(p) = rx.recv().await {
                            if let Some(ev) = parse(&p) {
                                deliver(&sinks, ev);
                            }
                        }
                    }
                    Err(e) => tracing::warn!(error = %e, "LISTEN failed"),
                }
                driver.abort();
                drop(client);
            }
            Err(e) => {
                tracing::warn!(error = %e, "the store's listener cannot connect");
                if let Some(f) = first.take() {
                    let _ = f.send(Err(StoreError::Backend(format!(
                        "the store's listener cannot connect: {e}"
                    ))));
                }
            }
        }
        tokio::time::sleep(RECONNECT_AFTER).await;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn payloads_are_read_back() {
        let id = Uuid::new_v4();
        assert_eq!(parse("queued"), Some(QueueEvent::Queued));
        assert_eq!(parse("delivery"), Some(QueueEvent::Delivery));
        assert_eq!(
            parse(&format!("cancel:{id}")),
            Some(QueueEvent::CancelRequested(id))
        );
        assert_eq!(
            parse(&format!("changed:{id}")),
            Some(QueueEvent::Changed(id))
        );
        assert_eq!(parse("cancel:nope"), None);
        assert_eq!(parse("other"), None);
    }
}
