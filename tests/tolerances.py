"""Named tolerances of the kernel tests, each with its reason.

The kernels run in float32 and take float32 inputs; the reference runs in float64 on the same
(float32-rounded) inputs, so the differences below are float32 arithmetic only.
"""

#: Relative error of E (eq. 4) against float64. E is assembled from five float32 sums over m
#: pixels (lane-wise per triangle run, or a work-group tree) of residuals against an estimated
#: mean and sd, so that a good fit (E much smaller than m) does not cancel; the bound holds
#: for good fits too.
E_RTOL = 1e-4

#: Relative error of the error an illumination field leaves (score(..., field=True)) against
#: float64, relative to that error itself. The kernels return float32 sums and the host solves
#: the field in float64; where the field removes most of E (a lit frame: 99% of it, 275 -> 1.9),
#: the sums' float32 rounding (about 1e-7 of E) is that much larger relative to what is left
#: (6e-6 measured there, 5e-7 where the field removes nothing).
FIELD_E_RTOL = 1e-4

#: Relative error of rho = log1p(E / 2 sigma_s^2): d rho <= d E / E, so the same bound.
RHO_RTOL = 1e-4

#: Absolute error of a sampled grey level (0..255): float32 barycentric positions (error about
#: 1e-7 of the coordinate, times a gradient of up to 255 per pixel) plus float32 interpolation.
SAMPLE_ATOL = 2e-2

#: Out-of-image counts may differ by this per particle: a position within float32 rounding
#: (~1e-5 pixels) of the image border can fall on either side of it.
OUTSIDE_ATOL = 2

#: Relative error of the robust error (the _robust score kernels) against float64. Each pixel's residual is
#: the difference of two O(1) float32 numbers (the standardised sample and the model texture),
#: about 1e-7 absolute each, with no cancellation-free rewrite as the total error has; a good
#: fit's residuals of about 0.02 then carry about 1e-5 relative error each, and the sum's
#: float32 rounding over thousands of pixels adds less.
ROBUST_E_RTOL = 1e-3

#: Absolute error of a search's residual (a standardised grey level minus the model texture)
#: against float64, per texture: a sample's error (SAMPLE_ATOL) divided by the texture's standard
#: deviation, plus this for the float32 standardisation and model texture (values of order 1).
RESIDUAL_ATOL = 1e-4

#: Error of a search's state (a pose or appearance parameter) against float64, relative to
#: ``1 + |value|``: the kernel keeps the state in double where the device has it, but the update
#: ``R r`` is a float32 sum over m pixels (relative error about 1e-6) and the states travel as
#: float32 (translations of hundreds of pixels: 1e-5 absolute, 1e-7 relative).
STATE_TOL = 1e-4

#: Error of a row of the gradient Jacobian against float64, relative to the row's norm: its
#: image part is a difference of two samples (each within SAMPLE_ATOL) times reference
#: positions of tens of pixels, through a float32 standardisation (1.2e-5 to 1.6e-5 measured).
JACOBIAN_RTOL = 1e-4
