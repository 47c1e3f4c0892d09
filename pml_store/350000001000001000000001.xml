<?xml version="1.0" encoding="UTF-8"?>
<!-- A GID-96 EPC (header 35, as the thesis' example): valid, but no GS1 URN to show.
     Inch box, 2.5 x 2 x 1.6 in (63.5 x 50.8 x 40.64 mm). -->
<PML>
  <EPC>350000001000001000000001</EPC>
  <VAL LABEL="LENGTH" UNIT="in">2.5</VAL>
  <VAL LABEL="WIDTH" UNIT="in">2</VAL>
  <VAL LABEL="HEIGHT" UNIT="in">1.6</VAL>
</PML>
