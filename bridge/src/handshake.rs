//! The join handshake: what a joining host asks, and what the run answers.
//!
//! Neither message has a `#[repr(C)]` layout (they hold text: the scenario, a host name, a
//! reason), so they cross as bincode 2 over serde, behind a preamble of their own: the magic
//! `SCJN`, then [`BRIDGE_VERSION`](crate::BRIDGE_VERSION) and the sender's `SCHEMA_VERSION`
//! (u32 little-endian each). A receiver reads the preamble first, so a peer of another version
//! gets a message naming both versions instead of a decoding error; bodies are decoded with a
//! size limit, so no message can make the receiver allocate more than [`MAX_MESSAGE`].

use serde::{Deserialize, Serialize};
use sitecrew_ipc_schema::{ModelDims, RolloutDims, SCHEMA_VERSION};

use crate::BRIDGE_VERSION;

/// Largest handshake message (bytes): a scenario file and a few names.
pub const MAX_MESSAGE: usize = 1 << 20;

/// Most actors one joined host may bring.
pub const MAX_ACTORS_PER_HOST: u32 = 64;

pub use sitecrew_ipc_schema::ACTOR_IDS_PER_HOST;

/// Most hosts that may join one run.
pub const MAX_HOSTS: u32 = 1000;

const MAGIC: [u8; 4] = *b"SCJN";

/// A joining host's request.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct JoinRequest {
    /// The host's name, for logs and status.
    pub host: String,
    /// Actors it will run.
    pub actors: u32,
    /// Environments per actor it asked for, if it asked (must be the run's).
    pub envs_per_actor: Option<u32>,
}

/// What a joined host needs to act in the run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RunInfo {
    /// The run id.
    pub run_id: String,
    /// The joined host's number in the run (1, 2, …).
    pub host: u32,
    /// Its first actor id.
    pub actor_id_base: u32,
    /// Where the scenario came from (an embedded name or a file name), for logs.
    pub scenario_origin: String,
    /// The scenario's TOML.
    pub scenario_toml: String,
    /// Steps per chunk.
    pub steps: u32,
    /// Environments per actor.
    pub envs: u32,
    /// Hidden units.
    pub hidden: u32,
    /// The run's seed (actors derive theirs from it and their id).
    pub seed: u64,
    /// Each actor's flow-control window.
    pub chunks_in_flight: u64,
    /// The model's shape: obs, state, hidden, choices, drive.
    pub model: [u32; 5],
    /// The chunks' shape: steps, envs, robots, obs, state, choices, drive, terms.
    pub rollout: [u32; 8],
}

impl RunInfo {
    /// The model's dims.
    pub fn model_dims(&self) -> ModelDims {
        let [obs, state, hidden, choices, drive] = self.model;
        ModelDims { obs, state, hidden, choices, drive }
    }

    /// The chunks' dims.
    pub fn rollout_dims(&self) -> RolloutDims {
        let [steps, envs, robots, obs, state, choices, drive, terms] = self.rollout;
        RolloutDims { steps, envs, robots, obs, state, choices, drive, terms }
    }

    /// The arrays of `model` and `rollout` from dims.
    pub fn shapes(model: ModelDims, r: RolloutDims) -> ([u32; 5], [u32; 8]) {
        (
            [model.obs, model.state, model.hidden, model.choices, model.drive],
            [r.steps, r.envs, r.robots, r.obs, r.state, r.choices, r.drive, r.terms],
        )
    }
}

/// The run's answer.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum JoinReply {
    /// Welcome: act in the run as described.
    Accepted(RunInfo),
    /// Not let in, and why.
    Refused(String),
}

/// `sitecrew scale --host`: the number of actors a joined host should run.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct ScaleRequest {
    /// Actors wanted on the host.
    pub actors: u32,
}

/// A joined host's answer to a [`ScaleRequest`].
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub enum ScaleReply {
    /// Scaling to this many actors.
    Done(u32, String),
    /// Not done, and why.
    Refused(String),
}

/// A handshake message that cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Not a handshake message at all.
    #[error("not a sitecrew join message ({0})")]
    NotOurs(String),
    /// A peer of another bridge protocol or schema version.
    #[error(
        "the peer speaks bridge protocol {theirs_bridge} with schema version {theirs_schema}; this sitecrew speaks bridge protocol {ours_bridge} with schema version {ours_schema}: run the same sitecrew on every host"
    )]
    Version {
        /// Our bridge protocol.
        ours_bridge: u32,
        /// Theirs.
        theirs_bridge: u32,
        /// Our schema version.
        ours_schema: u32,
        /// Theirs.
        theirs_schema: u32,
    },
    /// The body does not decode.
    #[error("the message does not decode: {0}")]
    Body(String),
}

fn config() -> impl bincode::config::Config {
    bincode::config::standard().with_limit::<MAX_MESSAGE>()
}

/// Encodes a message behind the preamble with our versions.
pub fn encode<T: Serialize>(message: &T) -> Vec<u8> {
    encode_as(message, BRIDGE_VERSION, SCHEMA_VERSION)
}

/// Encodes a message as a peer of the given versions would (for tests of the refusal).
pub fn encode_as<T: Serialize>(message: &T, bridge: u32, schema: u32) -> Vec<u8> {
    let mut out = MAGIC.to_vec();
    out.extend(bridge.to_le_bytes());
    out.extend(schema.to_le_bytes());
    // A message of our own types always encodes.
    out.extend(bincode::serde::encode_to_vec(message, config()).unwrap_or_default());
    out
}

/// Decodes a message, checking the preamble's versions against ours first.
pub fn decode<T: for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, DecodeError> {
    if bytes.len() > MAX_MESSAGE + 12 {
        return Err(DecodeError::NotOurs(format!("{} bytes, more than any join message", bytes.len())));
    }
    if bytes.len() < 12 || bytes[..4] != MAGIC {
        return Err(DecodeError::NotOurs("no SCJN preamble".into()));
    }
    let word = |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    let (bridge, schema) = (word(4), word(8));
    if bridge != BRIDGE_VERSION || schema != SCHEMA_VERSION {
        return Err(DecodeError::Version {
            ours_bridge: BRIDGE_VERSION,
            theirs_bridge: bridge,
            ours_schema: SCHEMA_VERSION,
            theirs_schema: schema,
        });
    }
    let (value, used) =
        bincode::serde::decode_from_slice(&bytes[12..], config()).map_err(|e| DecodeError::Body(e.to_string()))?;
    if used != bytes.len() - 12 {
        return Err(DecodeError::Body(format!("{} bytes left over after the message", bytes.len() - 12 - used)));
    }
    Ok(value)
}

/// The run's side of the handshake: what to answer `request` (raw bytes) as the `host`-th
/// joiner, given the run's `template` (its `host` and `actor_id_base` are filled here).
pub fn answer(request: &[u8], host: u32, template: &RunInfo) -> JoinReply {
    let req: JoinRequest = match decode(request) {
        Ok(r) => r,
        Err(e) => return JoinReply::Refused(e.to_string()),
    };
    if req.actors == 0 || req.actors > MAX_ACTORS_PER_HOST {
        return JoinReply::Refused(format!(
            "a host brings 1..={MAX_ACTORS_PER_HOST} actors; {} asked for {}",
            req.host, req.actors
        ));
    }
    if let Some(e) = req.envs_per_actor
        && e != template.envs
    {
        return JoinReply::Refused(format!(
            "this run's actors step {} environments each (its chunks have that shape); {} asked for {e}",
            template.envs, req.host
        ));
    }
    if host == 0 || host > MAX_HOSTS {
        return JoinReply::Refused(format!("this run takes at most {MAX_HOSTS} joined hosts"));
    }
    JoinReply::Accepted(RunInfo { host, actor_id_base: host * ACTOR_IDS_PER_HOST, ..template.clone() })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn template() -> RunInfo {
        RunInfo {
            run_id: "r1".into(),
            host: 0,
            actor_id_base: 0,
            scenario_origin: "default".into(),
            scenario_toml: "[site]\n".into(),
            steps: 32,
            envs: 32,
            hidden: 64,
            seed: 7,
            chunks_in_flight: 1,
            model: [10, 20, 64, 4, 2],
            rollout: [32, 32, 3, 10, 20, 4, 2, 6],
        }
    }

    fn req(actors: u32, envs: Option<u32>) -> Vec<u8> {
        encode(&JoinRequest { host: "b".into(), actors, envs_per_actor: envs })
    }

    #[test]
    fn a_good_request_gets_its_host_number_and_actor_ids() {
        let JoinReply::Accepted(info) = answer(&req(4, Some(32)), 2, &template()) else { panic!() };
        assert_eq!((info.host, info.actor_id_base), (2, 2000));
        assert_eq!(info.rollout_dims().envs, 32);
        let bytes = encode(&JoinReply::Accepted(info.clone()));
        assert_eq!(decode::<JoinReply>(&bytes).unwrap(), JoinReply::Accepted(info));
    }

    #[test]
    fn other_versions_and_bad_requests_are_refused_by_name() {
        let other = encode_as(&JoinRequest { host: "b".into(), actors: 1, envs_per_actor: None }, 1, 999);
        let JoinReply::Refused(why) = answer(&other, 1, &template()) else { panic!() };
        assert!(
            why.contains("schema version 999") && why.contains(&format!("schema version {SCHEMA_VERSION}")),
            "{why}"
        );
        let JoinReply::Refused(why) = answer(&req(0, None), 1, &template()) else { panic!() };
        assert!(why.contains("1..=64"), "{why}");
        let JoinReply::Refused(why) = answer(&req(2, Some(8)), 1, &template()) else { panic!() };
        assert!(why.contains("32 environments") && why.contains("asked for 8"), "{why}");
        let JoinReply::Refused(why) = answer(b"hello world!!", 1, &template()) else { panic!() };
        assert!(why.contains("preamble"), "{why}");
        let mut cut = req(2, None);
        cut.truncate(cut.len() - 1);
        assert!(matches!(decode::<JoinRequest>(&cut), Err(DecodeError::Body(_))));
        // A length that would make a decoder allocate a lot is refused by the limit.
        let mut huge = encode(&JoinRequest { host: String::new(), actors: 1, envs_per_actor: None });
        huge.truncate(12);
        huge.extend([0xfd, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0x0f]);
        assert!(decode::<JoinRequest>(&huge).is_err());
    }
}
