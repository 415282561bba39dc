//! Bad checkpoints through the learner API: each is refused with an error that names the file
//! and the offending tensor or key, and nothing of it is loaded. Also: finding the latest
//! checkpoint of a run directory, and the dims check `--resume` makes.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use sitecrew_ipc_schema::ModelDims;
use sitecrew_learner::LearnerError;
use sitecrew_learner::bench::synthetic_batch;
use sitecrew_learner::checkpoint::{self, Counters, SeqEntry};
use sitecrew_learner::ppo::{Ppo, PpoConfig};

fn dims() -> ModelDims {
    ModelDims { obs: 5, state: 7, hidden: 8, choices: 3, drive: 2 }
}

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sitecrew-ckpt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A learner after two updates, its checkpoint written in `d`; returns its path.
fn trained(d: &Path) -> PathBuf {
    let config = PpoConfig { epochs: 1, minibatches: 2, ..PpoConfig::default() };
    let mut ppo = Ppo::new(dims(), config, 3).unwrap();
    for k in 0..2 {
        let mut b = synthetic_batch(&dims(), 4, 8, k);
        b.version.iter_mut().for_each(|v| *v = ppo.version());
        ppo.update(&b).unwrap();
    }
    let counters = Counters {
        updates: 2,
        samples: 64,
        seqs: vec![SeqEntry { actor: 0, incarnation: 1, next: 5 }],
        ..Counters::default()
    };
    checkpoint::save_in(d, &ppo.to_checkpoint(counters).unwrap()).unwrap()
}

/// Rewrites a checkpoint file with `edit` applied to its tensors and metadata.
fn rewrite(
    src: &Path,
    dst: &Path,
    edit: impl FnOnce(&mut Vec<(String, Dtype, Vec<usize>, Vec<u8>)>, &mut HashMap<String, String>),
) {
    let bytes = std::fs::read(src).unwrap();
    let (_, header) = SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta = header.metadata().clone().unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<_> =
        st.tensors().into_iter().map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec())).collect();
    edit(&mut tensors, &mut meta);
    let views: Vec<(String, TensorView<'_>)> =
        tensors.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    std::fs::write(dst, safetensors::serialize(views, Some(meta)).unwrap()).unwrap();
}

/// The error of reading `path`, as text; it must be a checkpoint error naming the file.
fn refused(path: &Path) -> String {
    let err = checkpoint::read(path).unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, LearnerError::Checkpoint { .. }), "{msg}");
    assert!(msg.contains(&path.display().to_string()), "the error does not name the file: {msg}");
    msg
}

#[test]
fn a_valid_checkpoint_reads_back_and_is_found() {
    let d = dir("valid");
    let path = trained(&d);
    let meta = checkpoint::read_meta(&path).unwrap();
    assert_eq!((meta.policy_version, meta.dims, meta.rng_seed), (2, dims(), 3));
    assert_eq!(meta.counters.seqs, vec![SeqEntry { actor: 0, incarnation: 1, next: 5 }]);
    assert_eq!((meta.counters.next_incarnation(0), meta.counters.next_incarnation(1)), (2, 0));
    assert_eq!(checkpoint::latest_in(&d).unwrap(), Some(d.join(checkpoint::LATEST)));
    std::fs::remove_file(d.join(checkpoint::LATEST)).unwrap();
    // Without latest.safetensors, the highest version wins.
    std::fs::copy(&path, d.join(checkpoint::file_name(10))).unwrap();
    std::fs::copy(&path, d.join(checkpoint::file_name(9))).unwrap();
    assert_eq!(checkpoint::latest_in(&d).unwrap(), Some(d.join("checkpoint-000010.safetensors")));
    let versions: Vec<u64> = checkpoint::list_in(&d).unwrap().into_iter().map(|(v, _)| v).collect();
    assert_eq!(versions, vec![2, 9, 10]);
    // No temporary file is left behind by the atomic writes.
    assert!(std::fs::read_dir(&d).unwrap().all(|e| !e.unwrap().file_name().to_string_lossy().contains(".tmp")));
    let empty = dir("empty");
    assert_eq!(checkpoint::latest_in(&empty).unwrap(), None);
    let missing = d.join("no-such-run");
    assert!(checkpoint::latest_in(&missing).unwrap_err().to_string().contains("no-such-run"));
    std::fs::remove_dir_all(d).ok();
    std::fs::remove_dir_all(empty).ok();
}

#[test]
fn truncated_and_corrupt_files_are_refused() {
    let d = dir("cut");
    let path = trained(&d);
    let bytes = std::fs::read(&path).unwrap();
    let cut = d.join("cut.safetensors");
    for len in [0, 5, 100, bytes.len() / 2, bytes.len() - 1] {
        std::fs::write(&cut, &bytes[..len]).unwrap();
        let msg = refused(&cut);
        assert!(msg.contains("truncated"), "{len} bytes: {msg}");
    }
    // A header length field that is nonsense, and a header that is not JSON.
    let mut bad = bytes.clone();
    bad[..8].copy_from_slice(&u64::MAX.to_le_bytes());
    std::fs::write(&cut, &bad).unwrap();
    assert!(refused(&cut).contains("header"));
    let mut bad = bytes.clone();
    bad[8] = b'#';
    std::fs::write(&cut, &bad).unwrap();
    assert!(refused(&cut).contains("header"));
    // Not a safetensors file at all, and a safetensors file that is not ours.
    std::fs::write(&cut, b"this is not a checkpoint, just text that is long enough").unwrap();
    refused(&cut);
    rewrite(&path, &cut, |_, meta| {
        meta.insert("format".into(), "pt".into());
    });
    assert!(refused(&cut).contains("not a sitecrew checkpoint"));
    // A missing file is an I/O error naming it.
    let gone = d.join("gone.safetensors");
    assert!(checkpoint::read(&gone).unwrap_err().to_string().contains("gone.safetensors"));
    std::fs::remove_dir_all(d).ok();
}

#[test]
fn wrong_shape_dtype_missing_or_extra_tensors_are_named() {
    let d = dir("shape");
    let path = trained(&d);
    let out = d.join("bad.safetensors");
    rewrite(&path, &out, |t, _| {
        let w = t.iter_mut().find(|(n, ..)| n == "actor.l1.weight").unwrap();
        w.2 = vec![8, 5]; // [hidden, obs] instead of [obs, hidden]: same bytes, wrong shape
    });
    let msg = refused(&out);
    assert!(msg.contains("`actor.l1.weight`") && msg.contains("[8, 5]") && msg.contains("[5, 8]"), "{msg}");

    rewrite(&path, &out, |t, _| {
        let w = t.iter_mut().find(|(n, ..)| n == "critic.value.bias").unwrap();
        w.1 = Dtype::I32;
    });
    let msg = refused(&out);
    assert!(msg.contains("`critic.value.bias`") && msg.contains("dtype"), "{msg}");

    rewrite(&path, &out, |t, _| t.retain(|(n, ..)| n != "adam.moment_2.actor.task.weight"));
    assert!(refused(&out).contains("`adam.moment_2.actor.task.weight` is missing"));

    rewrite(&path, &out, |t, _| t.push(("actor.l3.weight".into(), Dtype::F32, vec![1], vec![0; 4])));
    assert!(refused(&out).contains("unknown tensor `actor.l3.weight`"));
    std::fs::remove_dir_all(d).ok();
}

#[test]
fn non_finite_values_and_bad_moments_are_named() {
    let d = dir("nan");
    let path = trained(&d);
    let out = d.join("bad.safetensors");
    for (tensor, i, value, needle) in [
        ("actor.l2.weight", 3, f32::NAN, "element 3 is NaN"),
        ("adam.moment_1.critic.l1.bias", 3, f32::INFINITY, "element 3 is inf"),
        ("adam.moment_2.actor.log_std", 1, -1.0, "element 1 is negative"),
    ] {
        rewrite(&path, &out, |t, _| {
            let w = t.iter_mut().find(|(n, ..)| n == tensor).unwrap();
            w.3[4 * i..4 * i + 4].copy_from_slice(&value.to_le_bytes());
        });
        let msg = refused(&out);
        assert!(msg.contains(&format!("`{tensor}`")) && msg.contains(needle), "{msg}");
    }
    std::fs::remove_dir_all(d).ok();
}

#[test]
fn bad_metadata_is_named_by_key() {
    let d = dir("meta");
    let path = trained(&d);
    let out = d.join("bad.safetensors");
    let cases: [(&str, Option<&str>, &str); 9] = [
        ("format_version", Some("2"), "format version 2"),
        ("schema_version", Some("1"), "`schema_version` = 1"),
        ("policy_version", None, "`policy_version` is missing"),
        ("policy_version", Some("two"), "`policy_version`"),
        ("layout_hash", Some("12345"), "`layout_hash`"),
        ("value_norm.running_mean", Some("NaN"), "`value_norm.running_mean`"),
        ("ppo_config", Some(r#"{"learning_rate": 1}"#), "learning_rate"),
        ("adam.steps", Some("{}"), "`adam.steps` has no entry `actor.l1.weight`"),
        ("surprise", Some("1"), "unknown metadata key `surprise`"),
    ];
    for (key, value, needle) in cases {
        rewrite(&path, &out, |_, meta| match value {
            Some(v) => {
                meta.insert(key.into(), v.into());
            }
            None => {
                meta.remove(key);
            }
        });
        let msg = refused(&out);
        assert!(msg.contains(needle), "{key}: {msg}");
    }
    // Dims that disagree with the tensors: the tensor is named with the shape the dims imply.
    rewrite(&path, &out, |_, meta| {
        meta.insert("dims.obs".into(), "6".into());
        meta.insert("layout_hash".into(), ModelDims { obs: 6, ..dims() }.layout_hash().to_string());
    });
    let msg = refused(&out);
    assert!(msg.contains("`actor.l1.weight`") && msg.contains("[6, 8]"), "{msg}");
    std::fs::remove_dir_all(d).ok();
}

#[test]
fn a_checkpoint_of_an_older_message_layout_with_the_same_observations_reads() {
    let d = dir("since");
    let path = trained(&d);
    let out = d.join("older.safetensors");
    // 8 laid the chunks out otherwise but had this build's observations; 9 and 7 did not.
    for (older, reads) in [(8, true), (9, false), (7, false)] {
        rewrite(&path, &out, |_, meta| {
            meta.insert("schema_version".into(), older.to_string());
        });
        if reads {
            assert_eq!(checkpoint::read(&out).unwrap().meta.policy_version, 2);
        } else {
            let msg = refused(&out);
            assert!(msg.contains(&format!("`schema_version` = {older}")), "{msg}");
        }
    }
    std::fs::remove_dir_all(d).ok();
}

#[test]
fn wrong_dims_are_named_field_by_field() {
    let d = dir("dims");
    let path = trained(&d);
    let meta = checkpoint::read_meta(&path).unwrap();
    assert!(checkpoint::check_dims(&path, &meta, &dims()).is_ok());
    let wanted = ModelDims { obs: 48, choices: 8, ..dims() };
    let msg = checkpoint::check_dims(&path, &meta, &wanted).unwrap_err().to_string();
    assert!(msg.contains("obs: 5 in the checkpoint, 48 wanted"), "{msg}");
    assert!(msg.contains("choices: 3 in the checkpoint, 8 wanted") && !msg.contains("hidden"), "{msg}");
    assert!(msg.contains(&path.display().to_string()), "{msg}");
    std::fs::remove_dir_all(d).ok();
}

#[test]
fn non_finite_weights_are_never_written() {
    let d = dir("write-nan");
    let path = trained(&d);
    let mut ckpt = checkpoint::read(&path).unwrap();
    ckpt.weights[7] = f32::NAN;
    let target = d.join("nan.safetensors");
    let msg = checkpoint::write(&target, &ckpt).unwrap_err().to_string();
    assert!(msg.contains("actor.l1.weight") && msg.contains("NaN"), "{msg}");
    assert!(!target.exists());
    // …and a failed save leaves the previous latest.safetensors as it was.
    let before = std::fs::read(d.join(checkpoint::LATEST)).unwrap();
    assert!(checkpoint::save_in(&d, &ckpt).is_err());
    assert_eq!(std::fs::read(d.join(checkpoint::LATEST)).unwrap(), before);
    std::fs::remove_dir_all(d).ok();
}
