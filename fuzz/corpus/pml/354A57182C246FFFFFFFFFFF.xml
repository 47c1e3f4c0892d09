<?xml version="1.0" encoding="UTF-8"?>
<!-- The thesis' own example (Lewis 2002, 10.5, Figure 10.4): 10 x 5 x 2 inches.
     UNIT is this project's extension; the thesis used inches throughout. -->
<PML>
  <EPC>354A57182C246FFFFFFFFFFF</EPC>
  <VAL LABEL="LENGTH" M="1" UNIT="in">10</VAL>
  <VAL LABEL="WIDTH" M="1" UNIT="in">5</VAL>
  <VAL LABEL="HEIGHT" M="1" UNIT="in">2</VAL>
</PML>
