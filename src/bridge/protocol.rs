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

fn field<'a>(obj: &'a Map<String, Value>, op: &str, key: &str) -> Result<&'a Value, String> {
    obj.get(key).ok_or_else(|| format!("`{op}` needs `{key}`"))
}

fn u32_at(v: &Value, what: &str) -> Result<u32, String> {
    v.as_u64()
        .and_then(|n| u32::try_from(n).ok())
        .ok_or_else(|| format!("{what} must be an integer in 0..=4294967295, got {v}"))
}

fn names(obj: &Map<String, Value>, op: &str) -> Result<Vec<String>, String> {
    let Some(v) = obj.get("parameterNames") else {
        return Ok(vec![]);
    };
    let arr = v
        .as_array()
        .ok_or_else(|| format!("`{op}`: `parameterNames` must be an array of strings"))?;
    arr.iter()
        .enumerate()
        .map(|(i, n)| {
            n.as_str()
                .map(str::to_string)
                .ok_or_else(|| format!("`{op}`: parameterNames[{i}] must be a string, got {n}"))
        })
        .collect()
}

fn request_id(obj: &Map<String, Value>, op: &str) -> Result<Option<String>, String> {
    match obj.get("id") {
        None | Some(Value::Null) => Ok(None),
        Some(Value::String(s)) => Ok(Some(s.clone())),
        Some(other) => Err(format!("`{op}`: `id` must be a string, got {other}")),
    }
}

/// Parse a client's text message.
pub fn parse_client_text(text: &str) -> Result<ClientOp, String> {
    let v: Value = serde_json::from_str(text).map_err(|e| format!("not valid JSON: {e}"))?;
    let obj = v
        .as_object()
        .ok_or_else(|| "a message is a JSON object with `op`".to_string())?;
    let op = match obj.get("op") {
        Some(Value::String(s)) => s.as_str(),
        Some(other) => return Err(format!("`op` must be a string, got {other}")),
        None => return Err("a message needs `op`".into()),
    };
    match op {
        "subscribe" => {
            let subs = field(obj, op, "subscriptions")?
                .as_array()
                .ok_or("`subscribe`: `subscriptions` must be an array")?;
            subs.iter()
                .enumerate()
                .map(|(i, s)| {
                    let id = s
                        .get("id")
                        .ok_or_else(|| format!("`subscribe`: subscriptions[{i}] needs `id`"))?;
                    let ch = s.get("channelId").ok_or_else(|| {
                        format!("`subscribe`: subscriptions[{i}] needs `channelId`")
                    })?;
                    Ok((
                        u32_at(id, &format!("subscriptions[{i}].id"))?,
                        u32_at(ch, &format!("subscriptions[{i}].channelId"))?,
                    ))
                })
                .collect::<Result<_, String>>()
                .map(ClientOp::Subscribe)
        }
        "unsubscribe" => {
            let ids = field(obj, op, "subscriptionIds")?
                .as_array()
                .ok_or("`unsubscribe`: `subscriptionIds` must be an array")?;
            ids.iter()
                .enumerate()
                .map(|(i, v)| u32_at(v, &format!("subscriptionIds[{i}]")))
                .collect::<Result<_, String>>()
                .map(ClientOp::Unsubscribe)
        }
        "getParameters" => Ok(ClientOp::GetParameters {
            names: names(obj, op)?,
            id: request_id(obj, op)?,
        }),
        "setParameters" => {
            let list = field(obj, op, "parameters")?
                .as_array()
                .ok_or("`setParameters`: `parameters` must be an array")?;
            let params = list
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let name = p.get("name").and_then(Value::as_str).ok_or_else(|| {
                        format!("`setParameters`: parameters[{i}] needs a string `name`")
                    })?;
                    Ok((
                        name.to_string(),
                        p.get("value").cloned().unwrap_or(Value::Null),
                    ))
                })
                .collect::<Result<_, String>>()?;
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
        other => Err(format!("unknown op `{other}`")),
    }
}

/// Parse a client's binary message: only service calls are accepted.
pub fn parse_client_binary(b: &[u8]) -> Result<ServiceCall, String> {
    let Some(&opcode) = b.first() else {
        return Err("empty binary message (byte 0: no opcode)".into());
    };
    if opcode == OP_CLIENT_MESSAGE_DATA {
        return Err(
            "client message data (opcode 0x01 at byte 0) refused: the bridge does not offer \
             clientPublish; call the /msm/command service"
                .into(),
        );
    }
    if opcode != OP_SERVICE_CALL_REQUEST {
        return Err(format!("unknown binary opcode 0x{opcode:02x} at byte 0"));
    }
    let u32_at = |i: usize, what: &str| -> Result<u32, String> {
        b.get(i..i + 4)
            .map(|s| u32::from_le_bytes(s.try_into().expect("4 bytes")))
            .ok_or_else(|| {
                format!(
                    "service call request ends at byte {} before its {what} (bytes {i}..{})",
                    b.len(),
                    i + 4
                )
            })
    };
    let service_id = u32_at(1, "service id")?;
    let call_id = u32_at(5, "call id")?;
    let len = u32_at(9, "encoding length")? as usize;
    let enc = b.get(13..13 + len).ok_or_else(|| {
        format!(
            "service call request: encoding length {len} at byte 9 runs past the end (byte {})",
            b.len()
        )
    })?;
    let encoding = std::str::from_utf8(enc)
        .map_err(|e| format!("service call request: encoding at byte 13 is not UTF-8: {e}"))?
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
        assert_eq!(
            parse_client_text(r#"{"op":"subscribe","subscriptions":[{"id":3,"channelId":1}]}"#),
            Ok(ClientOp::Subscribe(vec![(3, 1)]))
        );
        let e =
            parse_client_text(r#"{"op":"subscribe","subscriptions":[{"id":-1,"channelId":1}]}"#)
                .unwrap_err();
        assert!(e.contains("subscriptions[0].id"), "{e}");
        let e = parse_client_text(r#"{"op":"subscribe","subscriptions":[{"id":1}]}"#).unwrap_err();
        assert!(e.contains("channelId"), "{e}");
        assert_eq!(
            parse_client_text(
                r#"{"op":"setParameters","parameters":[{"name":"/gains/kp","value":2}],"id":"a"}"#
            ),
            Ok(ClientOp::SetParameters {
                params: vec![("/gains/kp".into(), json!(2))],
                id: Some("a".into())
            })
        );
        let e = parse_client_text(r#"{"op":"getParameters","parameterNames":[1]}"#).unwrap_err();
        assert!(e.contains("parameterNames[0]"), "{e}");
        assert!(parse_client_text(r#"{"op":"nope"}"#)
            .unwrap_err()
            .contains("`nope`"));
        assert!(parse_client_text("[1]").is_err());
        assert_eq!(
            parse_client_text(r#"{"op":"advertise","channels":[]}"#),
            Ok(ClientOp::Unsupported("advertise".into()))
        );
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
        let e = parse_client_binary(&b[..7]).unwrap_err();
        assert!(e.contains("byte 7") && e.contains("call id"), "{e}");
        let e = parse_client_binary(&b[..15]).unwrap_err();
        assert!(e.contains("encoding length 4"), "{e}");
        assert!(parse_client_binary(&[1, 0, 0, 0, 0])
            .unwrap_err()
            .contains("clientPublish"));
        assert!(parse_client_binary(&[]).unwrap_err().contains("byte 0"));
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
