"""Physics both nodes use: the nominal parameters (Tables 2.1-2.2), the converter and clutch equations
(2.5)-(2.9) and the linear model (2.34)."""
