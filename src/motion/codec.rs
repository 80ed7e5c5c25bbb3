//! The pose codec of a trained model: which pose feature channels the
//! auto-encoder models (the others were constant over the training data), the
//! values of the constant ones, and the min-max normalisation that maps the
//! modelled channels to [0, 1]. Decoding turns the auto-encoder's output back
//! into full pose features (see `pose`).

/// Kept channels, constants and per-channel range, as a bundle carries them.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseCodec {
    kept: Vec<usize>,
    constants: Vec<f64>,
    minimum: Vec<f64>,
    maximum: Vec<f64>,
}

impl PoseCodec {
    /// Checks that the parts agree: `constants` has one value per pose
    /// channel, `kept` is strictly increasing inside it, and `minimum` and
    /// `maximum` have one finite value per kept channel. The error names the
    /// part that is wrong.
    pub fn new(
        kept: Vec<usize>,
        constants: Vec<f64>,
        minimum: Vec<f64>,
        maximum: Vec<f64>,
    ) -> Result<Self, String> {
        let channels = constants.len();
        if kept.is_empty() {
            return Err("kept_channels is empty: the model would have nothing to output".into());
        }
        if let Some(window) = kept.windows(2).find(|w| w[0] >= w[1]) {
            return Err(format!(
                "kept_channels must be strictly increasing, but {} comes before {}",
                window[0], window[1]
            ));
        }
        if let Some(&last) = kept.last().filter(|&&last| last >= channels) {
            return Err(format!(
                "kept_channels names channel {last}, but constant_values has only {channels} channels"
            ));
        }
        for (name, values) in [("minimum", &minimum), ("maximum", &maximum)] {
            if values.len() != kept.len() {
                return Err(format!(
                    "{name} has {} values for {} kept channels",
                    values.len(),
                    kept.len()
                ));
            }
            if let Some(index) = values.iter().position(|v| !v.is_finite()) {
                return Err(format!("{name}[{index}] is not a finite number"));
            }
        }
        if let Some(index) = constants.iter().position(|v| !v.is_finite()) {
            return Err(format!("constant_values[{index}] is not a finite number"));
        }
        Ok(Self {
            kept,
            constants,
            minimum,
            maximum,
        })
    }

    /// Pose feature channels in all.
    pub fn channels(&self) -> usize {
        self.constants.len()
    }

    /// Channels the auto-encoder models.
    pub fn kept(&self) -> usize {
        self.kept.len()
    }

    /// One frame of the auto-encoder's [0, 1] space -> full pose features.
    /// Computed in double precision, as training's numpy codec does.
    pub fn decode(&self, unit: &[f64], out: &mut [f32]) {
        assert_eq!(unit.len(), self.kept.len(), "one value per kept channel");
        for (o, &c) in out.iter_mut().zip(&self.constants) {
            *o = c as f32;
        }
        for (k, &channel) in self.kept.iter().enumerate() {
            let range = self.maximum[k] - self.minimum[k];
            out[channel] = (unit[k] * range + self.minimum[k]) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decode_rescales_kept_channels_and_keeps_constants() {
        let codec = PoseCodec::new(
            vec![1, 3],
            vec![5.0, 0.0, 7.0, 0.0],
            vec![-1.0, 10.0],
            vec![1.0, 20.0],
        )
        .unwrap();
        let mut out = [0.0; 4];
        codec.decode(&[0.5, 0.25], &mut out);
        assert_eq!(out, [5.0, 0.0, 7.0, 12.5]);
    }

    #[test]
    fn inconsistent_parts_are_named() {
        let err = |kept, min: Vec<f64>| {
            let max = vec![1.0; min.len()];
            PoseCodec::new(kept, vec![0.0; 4], min, max).unwrap_err()
        };
        assert!(err(vec![2, 1], vec![0.0; 2]).contains("strictly increasing"));
        assert!(err(vec![1, 4], vec![0.0; 2]).contains("channel 4"));
        assert!(err(vec![1, 2], vec![0.0; 3]).contains("minimum has 3 values"));
        assert!(err(vec![1, 2], vec![0.0, f64::NAN]).contains("minimum[1]"));
        assert!(err(vec![], vec![]).contains("empty"));
    }
}
