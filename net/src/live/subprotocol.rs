//! The live view's door for clients of the older subprotocol name.
//!
//! The Foxglove SDK's server negotiates only `foxglove.sdk.v1` (and `.v1.1`). Lichtblick and
//! Foxglove Studio builds before the SDK offer only `foxglove.websocket.v1`, and the SDK answers
//! them HTTP 400. The two are the same protocol under two names (Foxglove says so; Lichtblick
//! and Flora added the new name as an alias), so a small proxy in front of the SDK's server
//! renames the offer in the client's handshake and the choice in the server's answer, then
//! passes the bytes through untouched. A client that offers an SDK name is passed through as
//! it is.

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

/// The name older clients offer.
pub const LEGACY: &str = "foxglove.websocket.v1";
/// The SDK's name for the same protocol.
pub const SDK: &str = "foxglove.sdk.v1";

/// The longest handshake head read before giving up on a connection.
const HEAD_MAX: usize = 16 * 1024;

/// Reads an HTTP head (up to and including the blank line); what was read after it, too.
async fn read_head<R: AsyncRead + Unpin>(r: &mut R) -> Option<(String, Vec<u8>)> {
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 1024];
    loop {
        if let Some(end) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            let rest = buf.split_off(end + 4);
            return Some((String::from_utf8(buf).ok()?, rest));
        }
        if buf.len() > HEAD_MAX {
            return None;
        }
        let n = r.read(&mut chunk).await.ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
    }
}

/// The head with its `Sec-WebSocket-Protocol` header(s) passed through `f` (header names are
/// case-insensitive); whether `f` changed any.
fn map_protocol_header(head: &str, f: impl Fn(&str) -> Option<String>) -> (String, bool) {
    let mut changed = false;
    let lines: Vec<String> = head
        .split("\r\n")
        .map(|line| {
            let Some((name, value)) = line.split_once(':') else {
                return line.to_string();
            };
            if !name.trim().eq_ignore_ascii_case("sec-websocket-protocol") {
                return line.to_string();
            }
            match f(value.trim()) {
                Some(v) => {
                    changed = true;
                    format!("{name}: {v}")
                }
                None => line.to_string(),
            }
        })
        .collect();
    (lines.join("\r\n"), changed)
}

/// A client's offer renamed for the SDK: `foxglove.websocket.v1` becomes `foxglove.sdk.v1`
/// when the client offers no SDK name itself.
pub fn rename_offer(head: &str) -> (String, bool) {
    let offers_sdk = head.lines().any(|l| {
        l.split_once(':').is_some_and(|(n, v)| {
            n.trim().eq_ignore_ascii_case("sec-websocket-protocol")
                && v.split(',').any(|p| p.trim().starts_with("foxglove.sdk."))
        })
    });
    if offers_sdk {
        return (head.to_string(), false);
    }
    map_protocol_header(head, |v| {
        v.split(',')
            .any(|p| p.trim() == LEGACY)
            .then(|| SDK.to_string())
    })
}

/// The server's choice renamed back for a client that offered the older name.
pub fn rename_choice(head: &str) -> String {
    map_protocol_header(head, |v| (v == SDK).then(|| LEGACY.to_string())).0
}

async fn serve(mut client: TcpStream, sdk_port: u16) {
    let Some((head, rest)) = read_head(&mut client).await else {
        return;
    };
    let (head, renamed) = rename_offer(&head);
    let Ok(mut server) = TcpStream::connect(("127.0.0.1", sdk_port)).await else {
        return;
    };
    if server.write_all(head.as_bytes()).await.is_err() || server.write_all(&rest).await.is_err() {
        return;
    }
    if renamed {
        let Some((answer, rest)) = read_head(&mut server).await else {
            return;
        };
        let answer = rename_choice(&answer);
        if client.write_all(answer.as_bytes()).await.is_err()
            || client.write_all(&rest).await.is_err()
        {
            return;
        }
    }
    let _ = tokio::io::copy_bidirectional(&mut client, &mut server).await;
}

/// Accepts on `listener` for as long as the task lives, each connection passed to the SDK's
/// server on `sdk_port` (loopback).
pub async fn run(listener: TcpListener, sdk_port: u16) {
    while let Ok((client, _)) = listener.accept().await {
        let _ = client.set_nodelay(true);
        tokio::spawn(serve(client, sdk_port));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const OFFER: &str = "GET / HTTP/1.1\r\nHost: x\r\nsec-websocket-protocol: foxglove.websocket.v1\r\nUpgrade: websocket\r\n\r\n";

    #[test]
    fn the_older_name_is_offered_as_the_sdk_one_and_answered_back() {
        let (head, renamed) = rename_offer(OFFER);
        assert!(renamed);
        assert!(
            head.contains("sec-websocket-protocol: foxglove.sdk.v1\r\n"),
            "{head}"
        );
        assert!(head.ends_with("\r\n\r\n") && head.contains("Upgrade: websocket"));
        let answer =
            "HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.sdk.v1\r\n\r\n";
        assert_eq!(
            rename_choice(answer),
            "HTTP/1.1 101 Switching Protocols\r\nSec-WebSocket-Protocol: foxglove.websocket.v1\r\n\r\n"
        );
        // A client that knows the SDK's names is passed through unchanged.
        let both = OFFER.replace(
            "foxglove.websocket.v1",
            "foxglove.websocket.v1, foxglove.sdk.v1",
        );
        assert_eq!(rename_offer(&both), (both.clone(), false));
        let other = OFFER.replace("foxglove.websocket.v1", "chat");
        assert_eq!(rename_offer(&other), (other.clone(), false));
    }
}
