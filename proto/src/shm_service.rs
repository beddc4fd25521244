//! The iceoryx2 services of replay's shared-memory ingest, described once
//! for both ends (feature `iceoryx2`): actors publish on them, replay
//! subscribes, and iceoryx2 refuses an end whose settings differ, so both
//! open them here. What the bytes on them mean is [`crate::shm`].

use crate::shm::{ALIGNMENT, MAX_NODES, MAX_PUBLISHERS, MAX_SUBSCRIBERS, SUBSCRIBER_BUFFER};
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventService;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as SampleService;

/// The two services of one ingest: messages (`[u8]` payloads in the layout
/// of [`crate::shm`]) and the event a publisher raises after each.
pub struct IngestServices {
    pub messages: SampleService<ipc::Service, [u8], ()>,
    pub events: EventService<ipc::Service>,
    // Declared last so that it is dropped after the services it opened.
    pub node: Node<ipc::Service>,
}

/// A node of this process; the process handles its own signals (iceoryx2
/// would otherwise install handlers of its own). Creating it also removes
/// the stale files of nodes whose processes died (iceoryx2's default
/// `cleanup_dead_nodes_on_creation`).
fn node() -> Result<Node<ipc::Service>, String> {
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("cannot create an iceoryx2 node: {e}"))
}

/// Opens (or creates) the ingest services called `name`.
pub fn open(name: &str) -> Result<IngestServices, String> {
    let service = ServiceName::new(name).map_err(|e| format!("invalid service name {name:?}: {e:?}"))?;
    let node = node()?;
    let messages = node
        .service_builder(&service)
        .publish_subscribe::<[u8]>()
        .payload_alignment(Alignment::new(ALIGNMENT).expect("a power of two"))
        .enable_safe_overflow(false)
        .subscriber_max_buffer_size(SUBSCRIBER_BUFFER)
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| format!("cannot open the publish-subscribe service {name:?}: {e}"))?;
    let events = node
        .service_builder(&service)
        .event()
        .max_notifiers(MAX_PUBLISHERS)
        .max_listeners(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
        .open_or_create()
        .map_err(|e| format!("cannot open the event service {name:?}: {e}"))?;
    Ok(IngestServices { messages, events, node })
}
