//! What to type next, added to a library error: the libraries name their options as their
//! configuration fields (`frame_rate`), the command line names them as flags (`--frame-rate`).

use maxv1_data::DataError;
use maxv1_data::vod::VodPoses;
use maxv1_eval::EvalError;
use maxv1_train::TrainError;

/// The flag of a configuration field.
fn flag(option: &str) -> String {
    format!("--{}", option.replace('_', "-"))
}

fn data_hint(e: &DataError) -> Option<String> {
    Some(match e {
        DataError::OutOfRange { option, .. } => format!("set {}", flag(option)),
        DataError::Conflict { needs, .. } => format!("add {}", flag(needs)),
        DataError::Exists { .. } => "choose another --out or --version, or pass --overwrite".into(),
        DataError::NoSingleVersion { .. } => "pass --version".into(),
        DataError::MissingPose { poses: VodPoses::Utm, .. } => "--vod-poses odometry reads odomToCamera instead".into(),
        _ => return None,
    })
}

fn eval_hint(e: &EvalError) -> Option<String> {
    Some(match e {
        EvalError::Join { .. } => "pass --allow-missing to evaluate the intersection".into(),
        EvalError::CollisionNeedsEgoFrame { .. } => "index it with maxv1 prepare --frame ego".into(),
        EvalError::RigOutOfRange { option, .. } => format!("set {}", flag(option)),
        EvalError::CameraHeightNeeded { .. } | EvalError::NoRoadPoints { .. } => "give --camera-height (metres)".into(),
        EvalError::Data(d) => return data_hint(d),
        _ => return None,
    })
}

fn train_hint(e: &TrainError) -> Option<String> {
    Some(match e {
        TrainError::RunExists { dir, earlier } if earlier.is_empty() => {
            format!("resume it with --resume {}, or choose another --out", dir.display())
        }
        TrainError::RunExists { .. } => "choose another --out, or remove them".into(),
        TrainError::NotAPlanner { dir, .. } => format!("train one with maxv1 train --model {}", dir.display()),
        TrainError::NotTheDemosFolder { .. } => "choose another --out".into(),
        TrainError::TinyIsNotAModel => "train it first: maxv1 train --model tiny".into(),
        TrainError::NoModel => "give --model, or model = \"...\" in the --config file".into(),
        TrainError::Data(d) => return data_hint(d),
        TrainError::Eval(e) => return eval_hint(e),
        TrainError::Stopped { source, .. } => return train_hint(source),
        _ => return None,
    })
}

/// `e` with the hint of the first library error in its chain that has one.
pub fn with_hint(e: anyhow::Error) -> anyhow::Error {
    let hint = e.chain().find_map(|c| {
        if let Some(d) = c.downcast_ref::<DataError>() {
            data_hint(d)
        } else if let Some(v) = c.downcast_ref::<EvalError>() {
            eval_hint(v)
        } else {
            c.downcast_ref::<TrainError>().and_then(train_hint)
        }
    });
    match hint {
        Some(h) => anyhow::anyhow!("{e:#}; {h}"),
        None => e,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_errors_get_their_flag() {
        let e = DataError::OutOfRange { option: "frame_rate", value: "3".into(), expected: "even".into() };
        assert_eq!(with_hint(e.into()).to_string(), "frame_rate = 3: even; set --frame-rate");
        let wrapped = TrainError::Data(DataError::NoSingleVersion { dataroot: "/d".into(), found: vec![] });
        let e = with_hint(anyhow::Error::from(wrapped).context("collision rate")).to_string();
        assert_eq!(e, "collision rate: no version folder with a scene.json in /d; pass --version");
        // An error with nothing to add keeps its chain.
        let plain = with_hint(anyhow::Error::from(DataError::Unsupported("x")).context("reading"));
        assert_eq!(format!("{plain:#}"), "reading: unsupported here: x");
    }
}
