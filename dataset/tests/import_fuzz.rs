//! The importers' parsers on mangled input: whatever the bytes, they answer
//! with tracks or an error, never a panic (proptest, a thousand cases per
//! format; `PROPTEST_CASES` runs more).

use cusgail_dataset::import::{highd, ngsim, sumo_fcd};
use proptest::prelude::*;
use std::path::Path;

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

/// `text` with a byte replaced, a span cut out and a few bytes inserted.
fn mangled(text: &str, at: usize, byte: u8, cut: (usize, usize), insert: Vec<u8>) -> Vec<u8> {
    let mut bytes = text.as_bytes().to_vec();
    let n = bytes.len();
    bytes[at % n] = byte;
    let (from, len) = (cut.0 % n, cut.1 % 16);
    bytes.drain(from..(from + len).min(n));
    let place = at.wrapping_mul(31) % (bytes.len() + 1);
    bytes.splice(place..place, insert);
    bytes
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(1024))]

    #[test]
    fn sumo_fcd_never_panics(at in any::<usize>(), byte in any::<u8>(), cut in (any::<usize>(), any::<usize>()),
                             insert in proptest::collection::vec(any::<u8>(), 0..8)) {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "fcd.xml", &mangled(FCD, at, byte, cut, insert));
        if let Ok(data) = sumo_fcd::parse(&[&path], &sumo_fcd::FcdOptions::default()) {
            let _ = data.fitted_road(&[&path]);
        }
    }

    #[test]
    fn ngsim_never_panics(at in any::<usize>(), byte in any::<u8>(), cut in (any::<usize>(), any::<usize>()),
                          insert in proptest::collection::vec(any::<u8>(), 0..8)) {
        let dir = tempfile::tempdir().unwrap();
        let path = write(dir.path(), "trajectories.csv", &mangled(NGSIM, at, byte, cut, insert));
        let _ = ngsim::parse(&[&path], None);
    }

    #[test]
    fn highd_never_panics(which in 0..3usize, at in any::<usize>(), byte in any::<u8>(),
                          cut in (any::<usize>(), any::<usize>()), insert in proptest::collection::vec(any::<u8>(), 0..8)) {
        let dir = tempfile::tempdir().unwrap();
        let files = [("07_tracks.csv", HIGHD_TRACKS), ("07_tracksMeta.csv", HIGHD_META), ("07_recordingMeta.csv", HIGHD_RECORDING)];
        for (k, (name, text)) in files.iter().enumerate() {
            let bytes = if k == which { mangled(text, at, byte, cut, insert.clone()) } else { text.as_bytes().to_vec() };
            write(dir.path(), name, &bytes);
        }
        for direction in [highd::Direction::Upper, highd::Direction::Lower] {
            let _ = highd::parse(&dir.path().join("07_tracks.csv"), direction);
        }
    }
}
