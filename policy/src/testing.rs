//! Shared test fixtures: a small generated data set and policies with
//! random weights.

use crate::Policy;
use crate::env::ExpertScenes;
use cusgail_dataset::{GenerateOptions, generate, stream_header, styles};
use cusgail_proto::cusgail::v1::{NamedTensor, PolicyArchitecture, PolicyWeights};
use cusgail_sim::observation::OBSERVATION_LEN;
use cusgail_sim::rng::Rng;
use cusgail_sim::road::Command;
use cusgail_sim::scenario::Scenario;
use std::sync::OnceLock;

/// Half a minute of expert traffic on the off-ramp segment, generated and
/// classified once per test binary: the file and its scenes.
fn fixture() -> &'static (tempfile::TempDir, ExpertScenes) {
    static FIXTURE: OnceLock<(tempfile::TempDir, ExpertScenes)> = OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("offramp.mcap");
        let options = GenerateOptions { minutes: 0.5, seed: 3, warmup_s: 60.0, scene: false };
        generate(&Scenario::load("offramp").unwrap(), &options, &path, &mut |_| {}).unwrap();
        // Classified, as local mode leaves every data set.
        let data = cusgail_dataset::read(&path).unwrap();
        let classification = styles::fit(&data, "offramp.mcap", &Default::default()).unwrap();
        styles::write_classification(&path, &classification).unwrap();
        let scenes = ExpertScenes::load(&path).unwrap();
        (dir, scenes)
    })
}

pub fn scenes() -> &'static ExpertScenes {
    &fixture().1
}

/// Where the data set of [`scenes`] lies.
pub fn dataset() -> std::path::PathBuf {
    fixture().0.path().join("offramp.mcap")
}

/// [`random_weights`] as a policy.
pub fn random_policy(history_frames: usize, head_scale: f32, seed: u64) -> Policy {
    Policy::from_weights(&random_weights(history_frames, head_scale, seed)).unwrap()
}

/// Version 3 of a style-conditioned policy with one branch per CIL command and
/// one hidden layer of random weights; `head_scale` scales its output weights
/// (large: saturated, effectively random actions).
pub fn random_weights(history_frames: usize, head_scale: f32, seed: u64) -> PolicyWeights {
    let mut rng = Rng::new(seed);
    let mut tensor = |name: &str, shape: &[u32], scale: f32| {
        let n = shape.iter().product::<u32>() as usize;
        let values: Vec<f32> = (0..n).map(|_| scale * (2.0 * rng.uniform() as f32 - 1.0)).collect();
        NamedTensor {
            name: name.into(),
            shape: shape.to_vec(),
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        }
    };
    let constant = |name: &str, len: u32, value: f32| NamedTensor {
        name: name.into(),
        shape: vec![len],
        data: std::iter::repeat_n(value.to_le_bytes(), len as usize).flatten().collect(),
    };
    let (frames, styles, branches, hidden) = (history_frames as u32, 3, Command::COUNT as u32, 16);
    let inputs = frames * OBSERVATION_LEN as u32;
    let architecture = PolicyArchitecture {
        frames,
        frame_len: OBSERVATION_LEN as u32,
        gru_hidden: 0,
        hidden: vec![hidden],
        style_classes: styles,
        latent_codes: 0,
        branches,
        action_low: vec![-4.0, -0.6],
        action_high: vec![4.0, 0.6],
    };
    let tensors = vec![
        constant("normalizer.mean", inputs, 0.0),
        constant("normalizer.std", inputs, 10.0),
        tensor("trunk.0.weight", &[hidden, inputs + styles], 1.0 / (inputs as f32).sqrt()),
        tensor("trunk.0.bias", &[hidden], 0.1),
        tensor("heads.mean.weight", &[branches, 2, hidden], head_scale),
        tensor("heads.mean.bias", &[branches, 2], head_scale),
        tensor("heads.log_std", &[branches, 2], 0.5),
    ];
    PolicyWeights {
        version: 3,
        architecture: Some(architecture),
        schema: stream_header(history_frames, "").schema,
        tensors,
        controlled_agents: 2,
        // As if every branch had trained.
        branch_samples: vec![1; branches as usize],
        ..PolicyWeights::default()
    }
}
