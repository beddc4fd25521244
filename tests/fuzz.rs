//! Fuzzing on stable Rust (proptest; `cargo fuzz` needs nightly): every
//! decoder and parser that takes bytes from outside the process, fed
//! mangled copies of valid inputs (the corpus: built-in scenarios, a random
//! policy's weights, a generated data set, encoded
//! chunks, small files of each importer's format) and arbitrary bytes. Whatever the input: an answer or an error, never a panic, an abort,
//! or a single allocation above [`MAX_ALLOCATION`] (the inputs are a few KB,
//! so a larger allocation is a size taken from the input unchecked).
//!
//! Experiment files, which only the learner parses, are fuzzed the same way
//! in its `experiment` unit tests (its libtorch would not load here).
//!
//! 256 cases per target by default; `PROPTEST_CASES=1000000 cargo test
//! --release --test fuzz` is the long run RELIABILITY.md reports.

use cusgail_dataset::import::{highd, ngsim, sumo_fcd};
use cusgail_proto::cusgail::v1::{PolicyWeights, StreamHeader, TrajectoryChunk};
use cusgail_proto::prost::Message;
use proptest::prelude::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::OnceLock;

/// Largest single allocation any input may cause.
const MAX_ALLOCATION: usize = 64 << 20;

/// The system allocator, noting the largest single allocation asked of it.
struct Largest;

thread_local! {
    /// Per thread: each target runs its cases on its own test thread.
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    LARGEST.with(|largest| largest.set(largest.get().max(size)));
}

// SAFETY: every call is passed on unchanged to the system allocator; the
// only addition is a thread-local maximum of the requested size (a const
// `Cell`, which needs no allocation and no destructor).
unsafe impl GlobalAlloc for Largest {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Largest = Largest;

/// The largest allocation of this case is within [`MAX_ALLOCATION`]; the
/// next case starts counting afresh (so that proptest shrinks to the input
/// that allocated, not to any input after it).
fn assert_allocations_bounded(target: &str) {
    let largest = LARGEST.with(|largest| largest.replace(0));
    assert!(largest <= MAX_ALLOCATION, "{target}: an allocation of {largest} bytes (bound {MAX_ALLOCATION})");
}

/// `bytes` with one byte replaced, a span of up to 16 cut out and `insert`
/// put in: the mutations of the importers' property tests.
fn mangled(bytes: &[u8], at: usize, byte: u8, cut: (usize, usize), insert: &[u8]) -> Vec<u8> {
    let mut bytes = bytes.to_vec();
    if bytes.is_empty() {
        return insert.to_vec();
    }
    let n = bytes.len();
    bytes[at % n] = byte;
    let (from, len) = (cut.0 % n, cut.1 % 16);
    bytes.drain(from..(from + len).min(n));
    let place = at.wrapping_mul(31) % (bytes.len() + 1);
    bytes.splice(place..place, insert.iter().copied());
    bytes
}

/// A mutation: where, which byte, what to cut, what to insert.
fn mutation() -> impl Strategy<Value = (usize, u8, (usize, usize), Vec<u8>)> {
    (any::<usize>(), any::<u8>(), (any::<usize>(), any::<usize>()), prop::collection::vec(any::<u8>(), 0..8))
}

const FCD: &str = r#"<?xml version="1.0" encoding="UTF-8"?>
<fcd-export>
    <timestep time="0.00">
        <vehicle id="a" x="10.5" y="1.9" angle="90.0" type="car" speed="20.0" lane="e_0"/>
        <vehicle id="b" x="30.0" y="5.6" angle="89.5" type="truck" speed="18.0" length="12" width="2.5" lane="e_1"/>
    </timestep>
    <timestep time="1.50">
        <vehicle id="a" x="40.5" y="1.9" angle="90.0" type="car" speed="20.0" lane="f_0"/>
        <vehicle id="b" x="57.0" y="5.6" angle="89.5" type="truck" speed="18.0" length="12" width="2.5" lane=":j_1"/>
    </timestep>
</fcd-export>
"#;

const NGSIM: &str = "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_Length,v_Width,v_Class,v_Vel,v_Acc,Lane_ID,Preceding,Following,Space_Headway,Time_Headway
1,10,3,0,6.1,100.0,0,0,15.0,6.0,2,40.0,0,1,0,0,0,0
1,11,3,0,6.1,104.0,0,0,15.0,6.0,2,40.0,0,1,0,0,0,0
2,10,3,0,18.2,80.0,0,0,45.0,8.5,3,35.0,0,2,0,0,0,0
1,12,3,0,6.2,108.0,0,0,15.0,6.0,2,40.0,0,1,0,0,0,0
";

const HIGHD_TRACKS: &str = "frame,id,x,y,width,height,xVelocity,yVelocity,laneId
1,1,10.0,24.0,4.5,2.0,30,0,5
2,1,11.2,24.0,4.5,2.0,30,0,5
1,2,300.0,9.0,12.0,2.5,-20,0,2
2,2,299.2,9.0,12.0,2.5,-20,0,2
";
const HIGHD_META: &str = "id,width,height,class,drivingDirection\n1,4.5,2.0,Car,2\n2,12.0,2.5,Truck,1\n";
const HIGHD_RECORDING: &str = "id,frameRate,locationId,speedLimit,upperLaneMarkings,lowerLaneMarkings,duration\n7,25,2,-1.00,8.5;12.0;15.5,20.0;23.5;27.0,8\n";

fn write(dir: &std::path::Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

/// A chunk of 3 samples of 4 features and 2 actions, every optional column set.
fn valid_chunk() -> TrajectoryChunk {
    let n = 3;
    TrajectoryChunk {
        samples: n as u32,
        observation: (0..n * 4).map(|i| i as f32).collect(),
        action: vec![0.5; n * 2],
        behaviour_log_prob: vec![-1.0; n],
        reward: vec![0.1; n],
        done: vec![false, false, true],
        truncated: vec![false; n],
        agent_id: vec![1, 2, 3],
        episode_id: vec![9; n],
        style: vec![0, 1, 2],
        command: vec![0; n],
        policy_version: vec![4; n],
        actor_id: vec![7; n],
        style_distance: vec![0.2; n],
        latent: vec![1; n],
        avoided: vec![false; n],
        synthesized: Vec::new(),
    }
}

fn shm_encoded(chunk: &TrajectoryChunk) -> Vec<u8> {
    let mut out = vec![0u8; cusgail_proto::shm::chunk_len(chunk).unwrap()];
    cusgail_proto::shm::encode_chunk_into(chunk, 5, &mut out).unwrap();
    out
}

fn small_header(features: usize, frames: u32, action_width: u32) -> StreamHeader {
    let mut header = cusgail_dataset::stream_header(1, "rollout");
    let schema = header.schema.as_mut().unwrap();
    let feature = schema.features[0].clone();
    schema.features = vec![feature; features];
    schema.history_frames = frames;
    header.action_width = action_width;
    header
}

/// A random policy's weights, encoded: the actors' input from the learner.
fn weights() -> &'static Vec<u8> {
    static WEIGHTS: OnceLock<Vec<u8>> = OnceLock::new();
    WEIGHTS.get_or_init(|| cusgail_policy::testing::random_weights(1, 0.1, 3).encode_to_vec())
}

/// A small data set (3 s of merge traffic, no scene), its bytes.
fn dataset() -> &'static Vec<u8> {
    static DATASET: OnceLock<Vec<u8>> = OnceLock::new();
    DATASET.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("small.mcap");
        let options = cusgail_dataset::GenerateOptions { minutes: 0.05, seed: 1, warmup_s: 20.0, scene: false };
        let scenario = cusgail_sim::scenario::Scenario::load("merge").unwrap();
        cusgail_dataset::generate(&scenario, &options, &path, &mut |_| {}).unwrap();
        std::fs::read(&path).unwrap()
    })
}

proptest! {
    #[test]
    fn shm_decoding_never_panics(m in mutation(), noise in prop::collection::vec(any::<u8>(), 0..512)) {
        let valid = shm_encoded(&valid_chunk());
        let _ = cusgail_proto::shm::decode(&mangled(&valid, m.0, m.1, m.2, &m.3));
        let _ = cusgail_proto::shm::decode(&noise);
        assert_allocations_bounded("proto::shm::decode");
    }

    #[test]
    fn replay_checks_every_chunk_and_layout_without_panicking(
        m in mutation(),
        features in 0usize..5000,
        frames in 0u32..100,
        action_width in 0u32..100,
    ) {
        use cusgail_replay::state::{State, TablesConfig};
        use cusgail_replay::store::{Layout, validate};
        let layout = Layout { observation_len: 4, action_width: 2 };
        let valid = valid_chunk().encode_to_vec();
        if let Ok(chunk) = TrajectoryChunk::decode(&mangled(&valid, m.0, m.1, m.2, &m.3)[..]) {
            let _ = validate(&chunk, layout);
        }
        // A stream header of any size: adopted only within the bounds.
        let config = TablesConfig {
            rollout_capacity: 1000,
            max_policy_lag: 1,
            rollout_limiter: cusgail_replay::rate_limiter::RateLimiter::min_size(1),
            generated_capacity: 1000,
            expert_sampling: cusgail_replay::tables::ExpertSampling::Uniform,
            seed: 1,
            memory_limit_bytes: 16 << 20,
        };
        let _ = State::new(config).adopt(&small_header(features, frames, action_width));
        assert_allocations_bounded("replay's chunk and layout checks");
    }

    #[test]
    fn policy_weights_load_or_are_refused(m in mutation(), widths in prop::collection::vec(any::<u32>(), 0..4)) {
        let mangled_bytes = mangled(weights(), m.0, m.1, m.2, &m.3);
        if let Ok(decoded) = PolicyWeights::decode(&mangled_bytes[..]) {
            let _ = cusgail_policy::Policy::from_weights(&decoded);
        }
        // Sizes that disagree with the tensors sent.
        let mut lying = PolicyWeights::decode(&weights()[..]).unwrap();
        let arch = lying.architecture.as_mut().unwrap();
        arch.hidden = widths;
        arch.gru_hidden = m.0 as u32;
        let _ = cusgail_policy::Policy::from_weights(&lying);
        assert_allocations_bounded("Policy::from_weights");
    }

    #[test]
    fn scenario_files_parse_or_are_refused(which in 0usize..4, m in mutation()) {
        let text = cusgail_sim::scenario::BUILTIN[which].1;
        let bytes = mangled(text.as_bytes(), m.0, m.1, m.2, &m.3);
        let _ = cusgail_sim::scenario::Scenario::from_toml(&String::from_utf8_lossy(&bytes), "fuzzed.toml");
        assert_allocations_bounded("Scenario::from_toml");
    }

    #[test]
    fn sumo_fcd_imports_or_is_refused(m in mutation()) {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "fcd.xml", &mangled(FCD.as_bytes(), m.0, m.1, m.2, &m.3));
        if let Ok(data) = sumo_fcd::parse(&[&path], &sumo_fcd::FcdOptions::default()) {
            let _ = data.fitted_road(&[&path]);
        }
        assert_allocations_bounded("sumo_fcd::parse");
    }

    #[test]
    fn ngsim_imports_or_is_refused(m in mutation()) {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "trajectories.csv", &mangled(NGSIM.as_bytes(), m.0, m.1, m.2, &m.3));
        if let Ok(data) = ngsim::parse(&[&path], None) {
            let _ = data.fitted_road(&[&path]);
        }
        assert_allocations_bounded("ngsim::parse");
    }

    #[test]
    fn highd_imports_or_is_refused(which in 0..3usize, m in mutation()) {
        let dir = tempfile::tempdir().unwrap();
        let files =
            [("07_tracks.csv", HIGHD_TRACKS), ("07_tracksMeta.csv", HIGHD_META), ("07_recordingMeta.csv", HIGHD_RECORDING)];
        for (k, (name, text)) in files.iter().enumerate() {
            let bytes = if k == which { mangled(text.as_bytes(), m.0, m.1, m.2, &m.3) } else { text.as_bytes().to_vec() };
            write(dir.path(), name, &bytes);
        }
        for direction in [highd::Direction::Upper, highd::Direction::Lower] {
            let _ = highd::parse(&dir.path().join("07_tracks.csv"), direction);
        }
        assert_allocations_bounded("highd::parse");
    }

    // Found by this target: a data set whose chunk record claimed a huge
    // uncompressed size aborted reading (mcap's MessageStream allocated
    // 7.6e18 bytes), and a string length up to 4 GiB was reserved before
    // the record was found too short; the reader now bounds every record
    // and checks every string's length against its record.
    #[test]
    fn data_sets_read_or_are_refused(m in mutation()) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("fuzzed.mcap");
        std::fs::write(&path, mangled(dataset(), m.0, m.1, m.2, &m.3)).unwrap();
        let _ = cusgail_dataset::read(&path);
        assert_allocations_bounded("cusgail_dataset::read");
    }
}
