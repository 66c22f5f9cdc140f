//! What the access-control list dropped: the count behind [`Faults::acl_denied`].
//!
//! zenoh's access control ([`crate::security`]) drops a message from an identity without the
//! right before the node's callbacks see it, so the node cannot count it itself. zenoh counts
//! it (its `stats` feature, reason `access-control`); the node reads that count from its own
//! admin space (`@/<zid>/<whatami>/metrics`, OpenMetrics text) on the publisher thread, about
//! once a second, never on the loop. The admin space is opened for reading only under an
//! authenticated mode, where the same list denies every remote query, so only the node itself
//! can read it.
//!
//! [`Faults::acl_denied`]: crate::wire::Faults::acl_denied

use std::time::Duration;

use zenoh::Wait;

/// The OpenMetrics family of messages dropped on the receive side, summed over every
/// transport, closed ones included (a histogram of their payload sizes; its `_count` lines, one
/// per priority and message kind, count the messages).
const DROPPED_RECEIVED: &str = "zenoh_rx_network_message_dropped_payload_bytes_count{";
/// The label zenoh gives a drop by its access control.
const BY_ACCESS_CONTROL: &str = "reason=\"access-control\"";
/// The label of a publication (`put`): the denials an operator cares about. Refused
/// subscriptions of unknown peers are dropped too, but they are not attempts to command the node.
const PUBLICATION: &str = "message=\"put\"";
/// The longest the publisher thread waits for its own admin space.
const QUERY_TIMEOUT: Duration = Duration::from_millis(500);
/// The most metric text read (the node's session has a handful of transports; zenoh's full
/// text for them is a few tens of kilobytes).
const MAX_METRICS_LEN: usize = 4 << 20;

/// The admin-space query: the totals only (no per-transport, per-link or per-key detail; the
/// totals keep what closed transports counted), no descriptions, uncompressed.
fn metrics_selector(session: &zenoh::Session) -> String {
    format!(
        "@/{}/*/metrics?per_transport=false;per_link=false;per_key=false;descriptors=false;compression=false",
        session.zid()
    )
}

/// Publications zenoh's access control has dropped on this session since it opened, or `None`
/// when the admin space did not answer (no access control, or the session is closing).
pub fn publications_denied(session: &zenoh::Session) -> Option<u64> {
    let replies = session
        .get(metrics_selector(session))
        .timeout(QUERY_TIMEOUT)
        .wait()
        .ok()?;
    let mut total = None;
    while let Ok(reply) = replies.recv() {
        let Ok(sample) = reply.result() else { continue };
        let bytes = sample.payload().to_bytes();
        if bytes.len() > MAX_METRICS_LEN {
            continue;
        }
        let Ok(text) = std::str::from_utf8(&bytes) else {
            continue;
        };
        *total.get_or_insert(0) += denied_publications_in(text);
    }
    total
}

/// Sums the denied publications in OpenMetrics `text` (one `_count` line per transport).
pub fn denied_publications_in(text: &str) -> u64 {
    text.lines()
        .filter(|line| line.starts_with(DROPPED_RECEIVED))
        .filter(|line| line.contains(BY_ACCESS_CONTROL) && line.contains(PUBLICATION))
        .filter_map(|line| line.rsplit(' ').next()?.trim().parse::<u64>().ok())
        .fold(0u64, u64::saturating_add)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_denied_publications_are_summed() {
        let text = concat!(
            // What zenoh 1.10.2 answers, local_id shortened.
            "zenoh_rx_network_message_dropped_payload_bytes_count{local_id=\"ea63\",local_whatami=\"peer\",priority=\"data\",message=\"put\",protocol=\"\",reason=\"access-control\"} 5\n",
            "zenoh_rx_network_message_dropped_payload_bytes_count{local_id=\"ea63\",local_whatami=\"peer\",priority=\"control\",message=\"put\",protocol=\"\",reason=\"access-control\"} 2\n",
            "zenoh_rx_network_message_dropped_payload_bytes_count{local_id=\"ea63\",local_whatami=\"peer\",priority=\"control\",message=\"declare\",protocol=\"\",reason=\"access-control\"} 4\n",
            "zenoh_rx_network_message_dropped_payload_bytes_count{local_id=\"ea63\",local_whatami=\"peer\",priority=\"data\",message=\"put\",protocol=\"\",reason=\"congestion\"} 9\n",
            "zenoh_tx_network_message_dropped_payload_bytes_count{local_id=\"ea63\",local_whatami=\"peer\",priority=\"data\",message=\"put\",protocol=\"\",reason=\"access-control\"} 3\n",
            "zenoh_rx_network_message_dropped_payload_bytes_sum{local_id=\"ea63\",local_whatami=\"peer\",priority=\"data\",message=\"put\",protocol=\"\",reason=\"access-control\"} 500.0\n",
            "zenoh_rx_network_message_dropped_payload_bytes_count{message=\"put\",reason=\"access-control\"} garbage\n",
            "# EOF\n",
        );
        assert_eq!(denied_publications_in(text), 7);
        assert_eq!(denied_publications_in(""), 0);
    }
}
