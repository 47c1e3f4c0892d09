<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sgtin:0614141.812347.1000 - long box, 130 x 75 x 65 mm, given in metres -->
<PML>
  <EPC>3034257BF7194EC0000003E8</EPC>
  <VAL LABEL="LENGTH" UNIT="m">0.13</VAL>
  <VAL LABEL="WIDTH" UNIT="m">0.075</VAL>
  <VAL LABEL="HEIGHT" UNIT="m">0.065</VAL>
</PML>
