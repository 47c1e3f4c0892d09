<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sgtin:0614141.812345.12346 - medium carton, 120 x 80 x 60 mm, each +/- 1 mm -->
<PML>
  <EPC>3034257BF7194E400000303A</EPC>
  <VAL LABEL="LENGTH" M="1" ACC="1" UNIT="mm">120</VAL>
  <VAL LABEL="WIDTH" M="1" ACC="1" UNIT="mm">80</VAL>
  <VAL LABEL="HEIGHT" M="1" ACC="1" UNIT="mm">60</VAL>
  <VAL LABEL="WEIGHT" M="1">0.35</VAL>
</PML>
