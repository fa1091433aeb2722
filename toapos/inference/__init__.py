"""The estimation side: mixture fitters, snapshot estimators, Kalman filters, the filter bank."""
