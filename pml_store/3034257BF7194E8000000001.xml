<?xml version="1.0" encoding="UTF-8"?>
<!-- urn:epc:id:sgtin:0614141.812346.1 - tray, 11 x 9 x 5 cm -->
<PML>
  <EPC>3034257BF7194E8000000001</EPC>
  <VAL LABEL="LENGTH" UNIT="cm">11</VAL>
  <VAL LABEL="WIDTH" UNIT="cm">9</VAL>
  <VAL LABEL="HEIGHT" UNIT="cm">5</VAL>
</PML>
