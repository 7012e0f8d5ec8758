//! The Foxglove WebSocket protocol as the bridge speaks it (docs/foxglove.md): the
//! subprotocols it accepts, the server's JSON messages, the binary message-data and
//! service-response frames, and the client's messages, parsed with errors that name the
//! field or byte offset that was wrong.

use crate::log::schema;
use serde_json::{json, Map, Value};

/// What `@foxglove/ws-protocol` clients (Lichtblick, older Foxglove) offer.
pub const SUBPROTOCOL_WEBSOCKET_V1: &str = "foxglove.websocket.v1";
/// What Foxglove's SDK clients offer (the same messages as `foxglove.websocket.v1`).
pub const SUBPROTOCOL_SDK_V1: &str = "foxglove.sdk.v1";
/// Every subprotocol the bridge answers.
pub const SUBPROTOCOLS: [&str; 2] = [SUBPROTOCOL_WEBSOCKET_V1, SUBPROTOCOL_SDK_V1];

/// Channel of the per-cycle samples (ros1msg `msmd/Sample`, as in the MCAP).
pub const SAMPLE_CHANNEL: u32 = 1;
/// Channel of the events (`foxglove.Log` JSON, as in the MCAP).
pub const EVENT_CHANNEL: u32 = 2;
/// Channel of the daemon's and the bridge's status (JSON).
pub const STATUS_CHANNEL: u32 = 3;
/// Topic of [`STATUS_CHANNEL`].
pub const STATUS_TOPIC: &str = "/msm/status";
/// Schema name of [`STATUS_CHANNEL`].
pub const STATUS_SCHEMA_NAME: &str = "msmd/Status";
/// The service that forwards one socket command.
pub const COMMAND_SERVICE: u32 = 1;
/// Name of [`COMMAND_SERVICE`].
pub const COMMAND_SERVICE_NAME: &str = "/msm/command";

/// Binary opcode of a server message-data frame.
pub const OP_MESSAGE_DATA: u8 = 0x01;
/// Binary opcode of a server service-call response.
pub const OP_SERVICE_CALL_RESPONSE: u8 = 0x03;
/// Binary opcode of a client service-call request.
pub const OP_SERVICE_CALL_REQUEST: u8 = 0x02;
/// Binary opcode of a client message-data frame (client publish, not offered).
pub const OP_CLIENT_MESSAGE_DATA: u8 = 0x01;
/// Bytes before the payload in a message-data frame: opcode, subscription id, timestamp.
pub const MESSAGE_DATA_HEADER: usize = 1 + 4 + 8;

/// Level of a status message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StatusLevel {
    Info = 0,
    Warning = 1,
    Error = 2,
}

/// The subprotocol to answer, given the `Sec-WebSocket-Protocol` header values the
/// client sent: the first one it offered that the bridge speaks.
pub fn select_subprotocol<'a>(offered: impl IntoIterator<Item = &'a str>) -> Option<&'static str> {
    offered
        .into_iter()
        .flat_map(|h| h.split(','))
        .map(str::trim)
        .find_map(|name| SUBPROTOCOLS.iter().copied().find(|s| *s == name))
}

/// The `serverInfo` message.
pub fn server_info(session_id: &str, allow_commands: bool, loop_rate_hz: f64) -> Value {
    json!({
        "op": "serverInfo",
        "name": "msmd foxglove bridge",
        "capabilities": ["parameters", "parametersSubscribe", "services"],
        "supportedEncodings": ["json"],
        "metadata": {
            "commands": if allow_commands { "allowed" } else { "refused" },
            "loop_rate_hz": loop_rate_hz.to_string(),
        },
        "sessionId": session_id,
    })
}

/// The `advertise` message: samples, events and status.
pub fn advertise() -> Value {
    json!({
        "op": "advertise",
        "channels": [
            {
                "id": SAMPLE_CHANNEL,
                "topic": schema::SAMPLE_TOPIC,
                "encoding": schema::SAMPLE_MESSAGE_ENCODING,
                "schemaName": schema::SAMPLE_SCHEMA_NAME,
                "schema": schema::SAMPLE_SCHEMA,
                "schemaEncoding": schema::SAMPLE_SCHEMA_ENCODING,
            },
            {
                "id": EVENT_CHANNEL,
                "topic": schema::EVENT_TOPIC,
                "encoding": schema::EVENT_MESSAGE_ENCODING,
                "schemaName": schema::EVENT_SCHEMA_NAME,
                "schema": schema::EVENT_SCHEMA,
                "schemaEncoding": schema::EVENT_SCHEMA_ENCODING,
            },
            {
                "id": STATUS_CHANNEL,
                "topic": STATUS_TOPIC,
                "encoding": "json",
                "schemaName": STATUS_SCHEMA_NAME,
                "schema": STATUS_SCHEMA,
                "schemaEncoding": "jsonschema",
            },
        ],
    })
}

/// The JSON schema of `/msm/status`: the daemon's `status` object and the bridge's own.
pub const STATUS_SCHEMA: &str = r#"{"title":"msmd/Status","type":"object","properties":{"daemon":{"type":"object","description":"the daemon's status response (docs/service.md)"},"bridge":{"type":"object","description":"the bridge: clients, samples received, lost and dropped"}}}"#;

/// The request schema of [`COMMAND_SERVICE`].
const COMMAND_REQUEST_SCHEMA: &str = r#"{"title":"msmd/Command","type":"object","description":"one socket command, e.g. {\"cmd\":\"step\",\"value\":0.0002}","properties":{"cmd":{"type":"string","enum":["mode","step","ramp","sine","triangle","chirp","hold","stop","gains"]}},"required":["cmd"]}"#;
/// The response schema of [`COMMAND_SERVICE`].
const COMMAND_RESPONSE_SCHEMA: &str = r#"{"title":"msmd/CommandResponse","type":"object","description":"the daemon's response: {\"ok\":true,...} or {\"ok\":false,\"error\":{...}}"}"#;

/// The `advertiseServices` message.
pub fn advertise_services() -> Value {
    let def = |name: &str, schema: &str| json!({"encoding": "json", "schemaName": name, "schemaEncoding": "jsonschema", "schema": schema});
    json!({
        "op": "advertiseServices",
        "services": [{
            "id": COMMAND_SERVICE,
            "name": COMMAND_SERVICE_NAME,
            "type": "msmd/Command",
            "request": def("msmd/Command", COMMAND_REQUEST_SCHEMA),
            "response": def("msmd/CommandResponse", COMMAND_RESPONSE_SCHEMA),
            "requestSchema": COMMAND_REQUEST_SCHEMA,
            "responseSchema": COMMAND_RESPONSE_SCHEMA,
        }],
    })
}

/// A `status` message.
pub fn status(level: StatusLevel, message: &str) -> Value {
    json!({"op": "status", "level": level as u8, "message": message})
}

/// A `parameterValues` message; `id` is echoed when the request had one.
pub fn parameter_values(params: &[(String, Value)], id: Option<&str>) -> Value {
    let list: Vec<Value> = params
        .iter()
        .map(|(name, value)| {
            let mut p = Map::new();
            p.insert("name".into(), json!(name));
            p.insert("value".into(), value.clone());
            if value.is_f64() || value.is_i64() || value.is_u64() {
                p.insert("type".into(), json!("float64"));
            }
            Value::Object(p)
        })
        .collect();
    let mut m = Map::new();
    m.insert("op".into(), json!("parameterValues"));
    m.insert("parameters".into(), Value::Array(list));
    if let Some(id) = id {
        m.insert("id".into(), json!(id));
    }
    Value::Object(m)
}

/// A `serviceCallFailure` message.
pub fn service_call_failure(service_id: u32, call_id: u32, message: &str) -> Value {
    json!({"op": "serviceCallFailure", "serviceId": service_id, "callId": call_id, "message": message})
}

/// Append one message-data frame to `out`.
#[inline]
pub fn message_data(subscription: u32, timestamp_ns: u64, payload: &[u8], out: &mut Vec<u8>) {
    out.push(OP_MESSAGE_DATA);
    out.extend_from_slice(&subscription.to_le_bytes());
    out.extend_from_slice(&timestamp_ns.to_le_bytes());
    out.extend_from_slice(payload);
}

/// A service-call response frame.
pub fn service_call_response(
    service_id: u32,
    call_id: u32,
    encoding: &str,
    payload: &[u8],
) -> Vec<u8> {
    let mut out = Vec::with_capacity(13 + encoding.len() + payload.len());
    out.push(OP_SERVICE_CALL_RESPONSE);
    out.extend_from_slice(&service_id.to_le_bytes());
    out.extend_from_slice(&call_id.to_le_bytes());
    out.extend_from_slice(&(encoding.len() as u32).to_le_bytes());
    out.extend_from_slice(encoding.as_bytes());
    out.extend_from_slice(payload);
    out
}

/// A text message from a client.
#[derive(Debug, Clone, PartialEq)]
pub enum ClientOp {
    /// (subscription id, channel id) pairs.
    Subscribe(Vec<(u32, u32)>),
    Unsubscribe(Vec<u32>),
    GetParameters {
        names: Vec<String>,
        id: Option<String>,
    },
    SetParameters {
        params: Vec<(String, Value)>,
        id: Option<String>,
    },
    SubscribeParameterUpdates(Vec<String>),
    UnsubscribeParameterUpdates(Vec<String>),
    /// A known op for a capability the bridge does not offer (client publish, connection
    /// graph, assets): refused with a status naming it.
    Unsupported(String),
}

/// A binary message from a client.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceCall {
    pub service_id: u32,
    pub call_id: u32,
    pub encoding: String,
    pub payload: Vec<u8>,
}

/// Why a client's text message was refused; the message names the op and the field.
#[derive(Debug, thiserror::Error)]
pub enum ClientTextError {
    #[error("not valid JSON: {0}")]
    NotJson(serde_json::Error),
    #[error("a message is a JSON object with `op`")]
    NotAnObject,
    #[error("`op` must be a string, got {0}")]
    OpNotAString(Value),
    #[error("a message needs `op`")]
    NoOp,
    #[error("unknown op `{0}`")]
    UnknownOp(String),
    /// A required field of the op is absent.
    #[error("`{op}` needs `{key}`")]
    Missing { op: String, key: &'static str },
    #[error("`{op}`: `{key}` must be an array")]
    NotAnArray { op: String, key: &'static str },
    #[error("`{op}`: `parameterNames` must be an array of strings")]
    NamesNotAnArray { op: String },
    #[error("`{op}`: parameterNames[{index}] must be a string, got {got}")]
    NameNotAString {
        op: String,
        index: usize,
        got: Value,
    },
    #[error("`{op}`: `id` must be a string, got {got}")]
    IdNotAString { op: String, got: Value },
    /// `subscriptions[index]` lacks `key` (`id` or `channelId`).
    #[error("`subscribe`: subscriptions[{index}] needs `{key}`")]
    SubscriptionField { index: usize, key: &'static str },
    #[error("`setParameters`: parameters[{index}] needs a string `name`")]
    ParameterName { index: usize },
    /// An id that is not a u32; `what` is its path in the message.
    #[error("{what} must be an integer in 0..=4294967295, got {got}")]
    NotAU32 { what: String, got: Value },
}

/// Why a client's binary message was refused; the message names the byte offset.
#[derive(Debug, thiserror::Error)]
pub enum ClientBinaryError {
    #[error("empty binary message (byte 0: no opcode)")]
    Empty,
    #[error(
        "client message data (opcode 0x01 at byte 0) refused: the bridge does not offer \
         clientPublish; call the /msm/command service"
    )]
    ClientPublish,
    #[error("unknown binary opcode 0x{0:02x} at byte 0")]
    UnknownOpcode(u8),
    /// The request ends (at byte `len`) before its `what` at bytes `start..end`.
    #[error("service call request ends at byte {len} before its {what} (bytes {start}..{end})")]
    Truncated {
        len: usize,
        what: &'static str,
        start: usize,
        end: usize,
    },
    #[error(
        "service call request: encoding length {encoding_len} at byte 9 runs past the end \
         (byte {len})"
    )]
    EncodingPastEnd { encoding_len: usize, len: usize },
    #[error("service call request: encoding at byte 13 is not UTF-8: {0}")]
    EncodingNotUtf8(std::str::Utf8Error),
}

type TextResult<T> = Result<T, ClientTextError>;

fn field<'a>(obj: &'a Map<String, Value>, op: &str, key: &'static str) -> TextResult<&'a Value> {
    obj.get(key).ok_or_else(|| ClientTextError::Missing {
        op: op.to_string(),
        key,
    })
}

fn array<'a>(
    obj: &'a Map<String, Value>,
    op: &str,
    key: &'static str,
) -> TextResult<&'a Vec<Value>> {
    field(obj, op, key)?
        .as_array()
        .ok_or_else(|| ClientTextError::NotAnArray {
            op: op.to_string(),
            key,
        })
}

fn u32_at(v: &Value, what: impl FnOnce() -> String) -> TextResult<u32> {
    v.as_u64()
        .and_then(|n| u32::try_from(n).ok())
        .ok_or_else(|| ClientTextError::NotAU32 {
            what: what(),
            got: v.clone(),
        })
}

fn names(obj: &Map<String, Value>, op: &str) -> TextResult<Vec<String>> {
    let Some(v) = obj.get("parameterNames") else {
        return Ok(vec![]);
    };
    let arr = v
        .as_array()
        .ok_or_else(|| ClientTextError::NamesNotAnArray { op: op.to_string() })?;
    arr.iter()
        .enumerate()
        .map(|(index, n)| {
            n.as_str()
                .map(str::to_string)
                .ok_or_else(|| ClientTextError::NameNotAString {
                    op: op.to_string(),
                    index,
                    got: n.clone(),
                })
        })
        .collect()
}

fn request_id(obj: &Map<String, Value>, op: &str) -> TextResult<Option<String>> {
    match obj.get("id") {
        None | Some(Value::Null) => Ok(None),
        Some(Value::String(s)) => Ok(Some(s.clone())),
        Some(other) => Err(ClientTextError::IdNotAString {
            op: op.to_string(),
            got: other.clone(),
        }),
    }
}

/// Parse a client's text message.
pub fn parse_client_text(text: &str) -> Result<ClientOp, ClientTextError> {
    let v: Value = serde_json::from_str(text).map_err(ClientTextError::NotJson)?;
    let obj = v.as_object().ok_or(ClientTextError::NotAnObject)?;
    let op = match obj.get("op") {
        Some(Value::String(s)) => s.as_str(),
        Some(other) => return Err(ClientTextError::OpNotAString(other.clone())),
        None => return Err(ClientTextError::NoOp),
    };
    match op {
        "subscribe" => array(obj, op, "subscriptions")?
            .iter()
            .enumerate()
            .map(|(index, s)| {
                let get = |key| {
                    s.get(key)
                        .ok_or(ClientTextError::SubscriptionField { index, key })
                };
                let (id, ch) = (get("id")?, get("channelId")?);
                Ok((
                    u32_at(id, || format!("subscriptions[{index}].id"))?,
                    u32_at(ch, || format!("subscriptions[{index}].channelId"))?,
                ))
            })
            .collect::<TextResult<_>>()
            .map(ClientOp::Subscribe),
        "unsubscribe" => array(obj, op, "subscriptionIds")?
            .iter()
            .enumerate()
            .map(|(i, v)| u32_at(v, || format!("subscriptionIds[{i}]")))
            .collect::<TextResult<_>>()
            .map(ClientOp::Unsubscribe),
        "getParameters" => Ok(ClientOp::GetParameters {
            names: names(obj, op)?,
            id: request_id(obj, op)?,
        }),
        "setParameters" => {
            let params = array(obj, op, "parameters")?
                .iter()
                .enumerate()
                .map(|(index, p)| {
                    let name = p
                        .get("name")
                        .and_then(Value::as_str)
                        .ok_or(ClientTextError::ParameterName { index })?;
                    Ok((
                        name.to_string(),
                        p.get("value").cloned().unwrap_or(Value::Null),
                    ))
                })
                .collect::<TextResult<_>>()?;
            Ok(ClientOp::SetParameters {
                params,
                id: request_id(obj, op)?,
            })
        }
        "subscribeParameterUpdates" => Ok(ClientOp::SubscribeParameterUpdates(names(obj, op)?)),
        "unsubscribeParameterUpdates" => Ok(ClientOp::UnsubscribeParameterUpdates(names(obj, op)?)),
        "advertise"
        | "unadvertise"
        | "subscribeConnectionGraph"
        | "unsubscribeConnectionGraph"
        | "fetchAsset" => Ok(ClientOp::Unsupported(op.to_string())),
        other => Err(ClientTextError::UnknownOp(other.to_string())),
    }
}

/// Parse a client's binary message: only service calls are accepted.
pub fn parse_client_binary(b: &[u8]) -> Result<ServiceCall, ClientBinaryError> {
    let Some(&opcode) = b.first() else {
        return Err(ClientBinaryError::Empty);
    };
    if opcode == OP_CLIENT_MESSAGE_DATA {
        return Err(ClientBinaryError::ClientPublish);
    }
    if opcode != OP_SERVICE_CALL_REQUEST {
        return Err(ClientBinaryError::UnknownOpcode(opcode));
    }
    let u32_at = |start: usize, what: &'static str| {
        b.get(start..start + 4)
            .map(|s| u32::from_le_bytes(s.try_into().expect("4 bytes")))
            .ok_or(ClientBinaryError::Truncated {
                len: b.len(),
                what,
                start,
                end: start + 4,
            })
    };
    let service_id = u32_at(1, "service id")?;
    let call_id = u32_at(5, "call id")?;
    let len = u32_at(9, "encoding length")? as usize;
    let enc = b
        .get(13..13 + len)
        .ok_or(ClientBinaryError::EncodingPastEnd {
            encoding_len: len,
            len: b.len(),
        })?;
    let encoding = std::str::from_utf8(enc)
        .map_err(ClientBinaryError::EncodingNotUtf8)?
        .to_string();
    Ok(ServiceCall {
        service_id,
        call_id,
        encoding,
        payload: b[13 + len..].to_vec(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn either_subprotocol_is_answered_with_the_one_offered() {
        assert_eq!(
            select_subprotocol(["foxglove.websocket.v1"]),
            Some(SUBPROTOCOL_WEBSOCKET_V1)
        );
        assert_eq!(
            select_subprotocol(["foxglove.sdk.v1"]),
            Some(SUBPROTOCOL_SDK_V1)
        );
        assert_eq!(
            select_subprotocol(["x, foxglove.sdk.v1 , foxglove.websocket.v1"]),
            Some(SUBPROTOCOL_SDK_V1)
        );
        assert_eq!(select_subprotocol(["foxglove.sdk.v1.1"]), None);
        assert_eq!(select_subprotocol(["", "chat"]), None);
    }

    #[test]
    fn message_data_frames_are_opcode_subscription_timestamp_payload() {
        let mut out = Vec::new();
        message_data(7, 0x0102_0304_0506_0708, &[9, 9], &mut out);
        assert_eq!(out, [1, 7, 0, 0, 0, 8, 7, 6, 5, 4, 3, 2, 1, 9, 9]);
        assert_eq!(out.len(), MESSAGE_DATA_HEADER + 2);
    }

    #[test]
    fn client_messages_parse_and_bad_ones_name_the_field() {
        let text = |t: &str| parse_client_text(t).unwrap();
        let refusal = |t: &str| parse_client_text(t).unwrap_err().to_string();
        assert_eq!(
            text(r#"{"op":"subscribe","subscriptions":[{"id":3,"channelId":1}]}"#),
            ClientOp::Subscribe(vec![(3, 1)])
        );
        let e = refusal(r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":1}]}"#);
        assert!(e.contains("subscriptions[0].id"), "{e}");
        let e = refusal(r#"{"op":"subscribe","subscriptions":[{"id":1}]}"#);
        assert!(e.contains("channelId"), "{e}");
        assert_eq!(
            text(
                r#"{"op":"setParameters","parameters":[{"name":"/gains/kp","value":2}],"id":"a"}"#
            ),
            ClientOp::SetParameters {
                params: vec![("/gains/kp".into(), json!(2))],
                id: Some("a".into())
            }
        );
        let e = refusal(r#"{"op":"getParameters","parameterNames":[1]}"#);
        assert!(e.contains("parameterNames[0]"), "{e}");
        assert!(refusal(r#"{"op":"nope"}"#).contains("`nope`"));
        assert!(parse_client_text("[1]").is_err());
        assert_eq!(
            text(r#"{"op":"advertise","channels":[]}"#),
            ClientOp::Unsupported("advertise".into())
        );
    }

    /// The refusals word for word, as clients see them in a status message.
    #[test]
    fn client_text_refusals_read_as_before() {
        let refusal = |t: &str| parse_client_text(t).unwrap_err().to_string();
        for (text, message) in [
            ("[1]", "a message is a JSON object with `op`"),
            (r#"{"op":3}"#, "`op` must be a string, got 3"),
            ("{}", "a message needs `op`"),
            (r#"{"op":"nope"}"#, "unknown op `nope`"),
            (r#"{"op":"subscribe"}"#, "`subscribe` needs `subscriptions`"),
            (
                r#"{"op":"subscribe","subscriptions":{}}"#,
                "`subscribe`: `subscriptions` must be an array",
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"channelId":1}]}"#,
                "`subscribe`: subscriptions[0] needs `id`",
            ),
            (
                r#"{"op":"subscribe","subscriptions":[{"id":1,"channelId":4294967296}]}"#,
                "subscriptions[0].channelId must be an integer in 0..=4294967295, got 4294967296",
            ),
            (
                r#"{"op":"unsubscribe","subscriptionIds":7}"#,
                "`unsubscribe`: `subscriptionIds` must be an array",
            ),
            (
                r#"{"op":"unsubscribe","subscriptionIds":[1,"x"]}"#,
                r#"subscriptionIds[1] must be an integer in 0..=4294967295, got "x""#,
            ),
            (
                r#"{"op":"getParameters","parameterNames":"kp"}"#,
                "`getParameters`: `parameterNames` must be an array of strings",
            ),
            (
                r#"{"op":"subscribeParameterUpdates","parameterNames":[null]}"#,
                "`subscribeParameterUpdates`: parameterNames[0] must be a string, got null",
            ),
            (
                r#"{"op":"getParameters","id":1}"#,
                "`getParameters`: `id` must be a string, got 1",
            ),
            (
                r#"{"op":"setParameters"}"#,
                "`setParameters` needs `parameters`",
            ),
            (
                r#"{"op":"setParameters","parameters":[{"value":1}]}"#,
                "`setParameters`: parameters[0] needs a string `name`",
            ),
        ] {
            assert_eq!(refusal(text), message, "{text}");
        }
        assert!(refusal("{").starts_with("not valid JSON: EOF"));
    }

    #[test]
    fn service_calls_parse_and_truncation_names_the_byte() {
        let mut b = vec![OP_SERVICE_CALL_REQUEST];
        b.extend_from_slice(&1u32.to_le_bytes());
        b.extend_from_slice(&42u32.to_le_bytes());
        b.extend_from_slice(&4u32.to_le_bytes());
        b.extend_from_slice(b"json{}");
        let call = parse_client_binary(&b).unwrap();
        assert_eq!(call.service_id, 1);
        assert_eq!(call.call_id, 42);
        assert_eq!(call.encoding, "json");
        assert_eq!(call.payload, b"{}");
        let refusal = |b: &[u8]| parse_client_binary(b).unwrap_err().to_string();
        assert_eq!(
            refusal(&b[..7]),
            "service call request ends at byte 7 before its call id (bytes 5..9)"
        );
        assert_eq!(
            refusal(&b[..15]),
            "service call request: encoding length 4 at byte 9 runs past the end (byte 15)"
        );
        assert_eq!(
            refusal(&[1, 0, 0, 0, 0]),
            "client message data (opcode 0x01 at byte 0) refused: the bridge does not offer \
             clientPublish; call the /msm/command service"
        );
        assert_eq!(refusal(&[]), "empty binary message (byte 0: no opcode)");
        assert_eq!(refusal(&[0x0a]), "unknown binary opcode 0x0a at byte 0");
        let mut bad = b[..13].to_vec();
        bad[9] = 1;
        bad.push(0xff);
        assert_eq!(
            refusal(&bad),
            "service call request: encoding at byte 13 is not UTF-8: invalid utf-8 sequence of \
             1 bytes from index 0"
        );
        let resp = service_call_response(1, 42, "json", b"{}");
        assert_eq!(resp[0], OP_SERVICE_CALL_RESPONSE);
        assert_eq!(&resp[13..17], b"json");
    }

    #[test]
    fn advertised_sample_schema_is_the_logs() {
        let a = advertise();
        let ch = &a["channels"][0];
        assert_eq!(ch["topic"], schema::SAMPLE_TOPIC);
        assert!(schema::is_sample_schema(ch["schema"].as_str().unwrap()));
        let _: Value = serde_json::from_str(STATUS_SCHEMA).unwrap();
        let _: Value = serde_json::from_str(COMMAND_REQUEST_SCHEMA).unwrap();
        let _: Value = serde_json::from_str(COMMAND_RESPONSE_SCHEMA).unwrap();
    }
}
