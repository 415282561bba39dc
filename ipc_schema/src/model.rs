//! The shapes of the MAPPO networks and the order of their parameters in a weights message.
//!
//! Both networks are MLPs with two ReLU hidden layers. Every linear layer stores its weight as
//! `[d_in, d_out]` row-major (burn's `Linear` layout), then its bias `[d_out]`. The actor (policy
//! π_θ) maps one robot's observation to task-choice logits and the mean of the drive action, with a
//! state-independent log standard deviation; the critic (V_φ) maps the centralized state to a
//! value. A weights message is every tensor of [`ModelDims::tensors`], in order, as one `[f32]`.

use iceoryx2::prelude::ZeroCopySend;

/// Shapes of the actor and critic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, ZeroCopySend)]
#[repr(C)]
pub struct ModelDims {
    /// Observation length per robot (actor input).
    pub obs: u32,
    /// Critic input length per robot (centralized state).
    pub state: u32,
    /// Hidden units of both hidden layers of both networks.
    pub hidden: u32,
    /// Task choices (K candidates + wait).
    pub choices: u32,
    /// Drive action dimensions.
    pub drive: u32,
}

/// One parameter tensor of a weights message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TensorSpec {
    /// Dotted name, e.g. `actor.l1.weight`.
    pub name: &'static str,
    /// Shape: `[rows, cols]` for weights, `[1, len]` for vectors.
    pub shape: [usize; 2],
    /// Offset of its first element in the flat message.
    pub offset: usize,
}

impl TensorSpec {
    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape[0] * self.shape[1]
    }

    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Its elements within a flat message.
    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.offset + self.len()
    }
}

/// Names of the tensors, in message order.
pub const TENSOR_NAMES: [&str; 15] = [
    "actor.l1.weight",
    "actor.l1.bias",
    "actor.l2.weight",
    "actor.l2.bias",
    "actor.task.weight",
    "actor.task.bias",
    "actor.drive.weight",
    "actor.drive.bias",
    "actor.log_std",
    "critic.l1.weight",
    "critic.l1.bias",
    "critic.l2.weight",
    "critic.l2.bias",
    "critic.value.weight",
    "critic.value.bias",
];

/// One tensor of a weights message, by name: `Tensor::LogStd as usize` is its index in
/// [`TENSOR_NAMES`] and [`ModelDims::tensors`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[allow(missing_docs)]
pub enum Tensor {
    ActorL1Weight,
    ActorL1Bias,
    ActorL2Weight,
    ActorL2Bias,
    ActorTaskWeight,
    ActorTaskBias,
    ActorDriveWeight,
    ActorDriveBias,
    /// The drive's log σ, one per drive dimension.
    LogStd,
    /// The first of the critic's tensors (they follow the actor's).
    CriticL1Weight,
    CriticL1Bias,
    CriticL2Weight,
    CriticL2Bias,
    CriticValueWeight,
    CriticValueBias,
}

impl ModelDims {
    /// Where `tensor` lies in a weights message.
    pub fn tensor(&self, tensor: Tensor) -> TensorSpec {
        self.tensors()[tensor as usize]
    }

    /// Every tensor with its shape and offset, in message order.
    pub fn tensors(&self) -> [TensorSpec; 15] {
        let (o, s, h, c, d) =
            (self.obs as usize, self.state as usize, self.hidden as usize, self.choices as usize, self.drive as usize);
        let shapes = [
            [o, h],
            [1, h],
            [h, h],
            [1, h],
            [h, c],
            [1, c],
            [h, d],
            [1, d],
            [1, d],
            [s, h],
            [1, h],
            [h, h],
            [1, h],
            [h, 1],
            [1, 1],
        ];
        let mut offset = 0;
        std::array::from_fn(|k| {
            let spec = TensorSpec { name: TENSOR_NAMES[k], shape: shapes[k], offset };
            offset += spec.len();
            spec
        })
    }

    /// Floats of every tensor, the actor's and the critic's: the learner's flat weights (a
    /// checkpoint's `weights`).
    pub fn total_len(&self) -> usize {
        self.tensors().iter().map(TensorSpec::len).sum()
    }

    /// Floats of the actor's tensors (they come first): a weights message, which carries the
    /// policy only (the critic never leaves the learner).
    pub fn actor_len(&self) -> usize {
        self.tensor(Tensor::CriticL1Weight).offset
    }

    /// A hash of the layout (FNV-1a over the dims and tensor names), carried in weights headers so
    /// a receiver can refuse weights of another shape.
    pub fn layout_hash(&self) -> u64 {
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |bytes: &[u8]| {
            for &b in bytes {
                h ^= b as u64;
                h = h.wrapping_mul(0x0000_0100_0000_01b3);
            }
        };
        for v in [self.obs, self.state, self.hidden, self.choices, self.drive] {
            eat(&v.to_le_bytes());
        }
        for name in TENSOR_NAMES {
            eat(name.as_bytes());
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn named_tensors_are_where_their_names_are() {
        let d = ModelDims { obs: 3, state: 4, hidden: 5, choices: 2, drive: 2 };
        for (t, name) in [
            (Tensor::ActorL1Weight, "actor.l1.weight"),
            (Tensor::ActorDriveBias, "actor.drive.bias"),
            (Tensor::LogStd, "actor.log_std"),
            (Tensor::CriticL1Weight, "critic.l1.weight"),
            (Tensor::CriticValueBias, "critic.value.bias"),
        ] {
            assert_eq!(d.tensor(t).name, name);
        }
        assert_eq!(d.tensor(Tensor::LogStd).len(), 2);
    }

    #[test]
    fn offsets_are_contiguous_and_sized_by_hand() {
        let d = ModelDims { obs: 48, state: 96, hidden: 64, choices: 8, drive: 2 };
        let t = d.tensors();
        // actor: 48·64 + 64 + 64·64 + 64 + 64·8 + 8 + 64·2 + 2 + 2 = 3072+64+4096+64+512+8+128+2+2 = 7948
        assert_eq!(d.actor_len(), 7948);
        // critic: 96·64 + 64 + 64·64 + 64 + 64 + 1 = 6144+64+4096+64+64+1 = 10433
        assert_eq!(d.total_len(), 7948 + 10433);
        for w in t.windows(2) {
            assert_eq!(w[0].offset + w[0].len(), w[1].offset);
        }
        assert_eq!(t[4].shape, [64, 8]);
    }

    #[test]
    fn layout_hash_changes_with_any_dim() {
        let a = ModelDims { obs: 48, state: 96, hidden: 64, choices: 8, drive: 2 };
        let b = ModelDims { choices: 9, ..a };
        assert_ne!(a.layout_hash(), b.layout_hash());
        assert_eq!(a.layout_hash(), a.layout_hash());
    }
}
