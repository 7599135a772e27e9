//! Which preset track logs call for when none is given: the rate and kind of road of
//! the dataset they come from. `mtft predict` and `mtft eval` build their scenes with it
//! when neither a flag nor the weights fix the preset.

use std::path::PathBuf;

use super::{read_input_lenient, DataError, Format, Input, ReadOptions};
use crate::Preset;

/// Why no single preset could be chosen for a set of logs.
#[derive(Debug, thiserror::Error)]
pub enum PresetError {
    /// An MCAP log (read to see whether its tracks have a driving direction) could not
    /// be read.
    #[error(transparent)]
    Data(#[from] DataError),
    /// Two logs call for presets that differ.
    #[error("{} calls for the {first_preset} preset and {} for {second_preset}: give --preset, or run them separately", first.display(), second.display())]
    Mixed {
        first: PathBuf,
        first_preset: Preset,
        second: PathBuf,
        second_preset: Preset,
    },
    #[error("no input")]
    NoInput,
}

/// The preset of one log: highD logs highd, NGSIM ngsim; Argoverse, INTERACTION and
/// generic CSV argoverse; MCAP highd when a track has a driving direction (a highway
/// recording), else argoverse.
pub fn of_input(input: &Input, read: &ReadOptions) -> Result<Preset, DataError> {
    Ok(match input.format {
        Format::Highd => Preset::Highd,
        Format::Ngsim => Preset::Ngsim,
        Format::Mcap => {
            let (recs, _) = read_input_lenient(input, read)?;
            if recs
                .iter()
                .flat_map(|r| &r.tracks)
                .any(|t| t.direction != 0)
            {
                Preset::Highd
            } else {
                Preset::Argoverse
            }
        }
        Format::Argoverse | Format::Interaction | Format::Csv => Preset::Argoverse,
    })
}

/// The one preset all `inputs` call for ([`of_input`]); logs that call for different
/// presets are an error naming the first two.
pub fn of_inputs(inputs: &[Input], read: &ReadOptions) -> Result<Preset, PresetError> {
    let mut found: Option<(Preset, &Input)> = None;
    for input in inputs {
        let p = of_input(input, read)?;
        match found {
            Some((q, first)) if q != p => {
                return Err(PresetError::Mixed {
                    first: first.path.clone(),
                    first_preset: q,
                    second: input.path.clone(),
                    second_preset: p,
                })
            }
            None => found = Some((p, input)),
            _ => {}
        }
    }
    found.map(|f| f.0).ok_or(PresetError::NoInput)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn input(path: &str, format: Format) -> Input {
        Input {
            path: PathBuf::from(path),
            format,
        }
    }

    #[test]
    fn logs_of_one_dataset_call_for_its_preset() {
        let read = ReadOptions::default();
        let logs = [
            input("a.csv", Format::Argoverse),
            input("b.csv", Format::Interaction),
            input("c.csv", Format::Csv),
        ];
        assert_eq!(of_inputs(&logs, &read).unwrap(), Preset::Argoverse);
        let logs = [input("n.txt", Format::Ngsim)];
        assert_eq!(of_inputs(&logs, &read).unwrap(), Preset::Ngsim);
    }

    #[test]
    fn logs_of_two_presets_are_refused_naming_both() {
        let read = ReadOptions::default();
        let logs = [
            input("01_tracks.csv", Format::Highd),
            input("1.csv", Format::Argoverse),
        ];
        let e = of_inputs(&logs, &read).unwrap_err().to_string();
        assert_eq!(
            e,
            "01_tracks.csv calls for the highd preset and 1.csv for argoverse: give --preset, or run them separately"
        );
        assert!(matches!(of_inputs(&[], &read), Err(PresetError::NoInput)));
    }
}
