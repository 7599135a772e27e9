//! The CSV writer of [`Predictions`] (the layout is in the module doc of [`super`]).

use std::fmt::Write as _;

use super::{round6, Predictions};
use crate::eval::csv_field;

impl Predictions {
    /// The CSV of the module doc.
    pub fn to_csv(&self) -> String {
        let mut s =
            String::from("recording,target_id,prediction_time,model,step,time,x,y,true_x,true_y\n");
        for sc in &self.scenes {
            let rec = csv_field(&sc.recording);
            let id = csv_field(&sc.target_id);
            for (m, pred) in self.models.iter().zip(&sc.predicted) {
                let m = csv_field(m);
                for (k, p) in pred.iter().enumerate() {
                    let _ = write!(
                        s,
                        "{rec},{id},{},{m},{},{},{},{}",
                        round6(sc.prediction_time),
                        k + 1,
                        self.step_time(sc, k + 1),
                        self.out(p[0]),
                        self.out(p[1])
                    );
                    match sc.truth.as_ref().and_then(|t| t.get(k)).copied().flatten() {
                        Some(q) => {
                            let _ = writeln!(s, ",{},{}", self.out(q[0]), self.out(q[1]));
                        }
                        None => s.push_str(",,\n"),
                    }
                }
            }
        }
        s
    }
}
